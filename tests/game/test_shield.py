"""SPEC 19's shield inside the DP and her trembling hand: the leader subproblem on a face of the simplex
(torchstack.game.faces), fse_dp's ``allowed`` and ``tremble``. With every action allowed and eps = 0 the
answers are today's, bit for bit."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from face_reference import face_lp_value, face_slsqp_best

from torchstack.config import KEEP, ScenarioConfig
from torchstack.game.faces import project_simplex
from torchstack.game.fse import follower_stage, fse_dp
from torchstack.game.safety import keep_viable
from torchstack.game.scenario import build_tables
from torchstack.game.solver import LeaderSolverOptions, leader_objective, solve_leader
from torchstack.game.stackelberg_lp import stackelberg_lp_optima
from torchstack.game.warm import solve_leader_warm

DATA = Path(__file__).resolve().parents[1] / "data"
KERNELS = ["torch"] + (["numba"] if __import__("importlib").util.find_spec("numba") else [])


def random_faces(n, seed, keep_full_every=2):
    g = torch.Generator().manual_seed(seed)
    allowed = torch.rand(n, 6, generator=g) < 0.5
    allowed[torch.arange(n), torch.randint(6, (n,), generator=g)] = True
    allowed[::keep_full_every] = True
    return allowed


@pytest.mark.parametrize("kernel", KERNELS)
def test_instances_with_every_action_allowed_are_solved_to_the_bit(kernel):
    """(a) In a batch where some instances are restricted to a face, every unrestricted one gets the answer
    of the solver without ``allowed``, value and strategy to the bit (torch.equal): 320 reference instances at
    lam = 10 and 150 at each of lam = 30 and 1000 (the strong Stackelberg candidates); ``allowed`` all True
    is the solver without it; an instance repeated with another face is solved on its own face."""
    opt = LeaderSolverOptions(kernel=kernel)
    ref, lams = np.load(DATA / "leader_reference.npz"), np.load(DATA / "leader_reference_lambdas.npz")
    sets = [(ref["A"][::10][:320], ref["B"][::10][:320], 10.0)]
    sets += [(lams["A"][lams["lam"] == lam], lams["B"][lams["lam"] == lam], lam) for lam in (30.0, 1000.0)]
    for i, (A, B, lam) in enumerate(sets):
        A, B = torch.from_numpy(A).double(), torch.from_numpy(B).double()
        allowed = random_faces(A.shape[0], i)
        v0, u0 = solve_leader(A, B, lam, opt)
        v1, u1 = solve_leader(A, B, lam, opt, allowed=allowed)
        full = allowed.all(-1)
        assert 0 < int(full.sum()) < A.shape[0]
        assert torch.equal(v1[full], v0[full]) and torch.equal(u1[full], u0[full]), lam
        assert bool((u1[~allowed] == 0).all()) and bool((v1 <= v0 + 1e-9).all())
        v2, u2 = solve_leader(A, B, lam, opt, allowed=torch.ones(6, dtype=torch.bool))
        assert torch.equal(v2, v0) and torch.equal(u2, u0)
    A = torch.from_numpy(ref["A"][:2]).double().repeat(2, 1, 1)
    B = torch.from_numpy(ref["B"][:2]).double().repeat(2, 1, 1)
    _, alone = solve_leader(A[:1], B[:1], 10.0)
    faces = torch.ones(4, 6, dtype=torch.bool)
    faces[2] = alone[0] == 0  # instance 0 again, without the actions it plays
    assert bool(faces[2].any())
    v, u = solve_leader(A, B, 10.0, allowed=faces)
    assert bool((u[2][~faces[2]] == 0).all()) and torch.equal(u[0], alone[0]) and torch.equal(u[1], u[3])


@pytest.mark.parametrize("kernel", KERNELS)
def test_faces_reach_150_start_slsqp_on_the_face_reference_set(kernel):
    """(b, c) The 480 instances of tests/data/leader_reference_faces.npz (benchmarks/make_face_reference.py: random
    faces over random A, B at lam = 1, 10, 30; paper-DP composites with the real A_safe under both lane-change
    rules, and traffic-DP ones with the mask of their step): never short of 150-start SLSQP on the face by more
    than 1e-9 (SPEC 18), nor of the reference by 1e-4; exactly 0 on every forbidden action; the value is the
    objective at the strategy; at lam = 30 never above the strong Stackelberg value on the face (+1e-6) where
    the face has two actions or more. (With one action the value is a softmax average of A's row, above the
    best response's entry wherever the response weighs better ones: measured up to 3.5e-3 at lam = 30, and
    150-start SLSQP is as high; at lam = 1 and 10 the quantal value exceeds the LP's on larger faces too.)"""
    d = np.load(DATA / "leader_reference_faces.npz")
    A, B, F = torch.from_numpy(d["A"]).double(), torch.from_numpy(d["B"]).double(), torch.from_numpy(d["allowed"])
    assert A.shape == (480, 6, 6) and set(d["lam"].tolist()) == {1.0, 10.0, 30.0}
    for lam in (1.0, 10.0, 30.0):
        m = d["lam"] == lam
        mt = torch.from_numpy(m)
        v, u = solve_leader(A[mt], B[mt], lam, LeaderSolverOptions(kernel=kernel), allowed=F[mt])
        short = d["slsqp"][m] - v.numpy()
        assert short.max() <= 1e-9, f"lam {lam}: instance {int(short.argmax())} short of SLSQP by {short.max():.3g}"
        assert (d["reference"][m] - v.numpy()).max() <= 1e-4
        assert bool((u[~F[mt]] == 0).all()) and bool((u >= 0).all())
        assert torch.allclose(u.sum(-1), torch.ones(len(v)), atol=1e-12, rtol=0)
        assert torch.allclose(v, leader_objective(A[mt], B[mt], u, lam), atol=1e-12, rtol=0)
        if lam >= 30:
            wide = F[mt].sum(-1).numpy() >= 2
            assert (v.numpy() - d["lp"][m])[wide].max() <= 1e-6
        one = F[mt].sum(-1) == 1  # a single allowed action: the value is fixed
        assert torch.equal(u[one], F[mt][one].double())


def test_faces_reach_50_start_slsqp_on_new_instances():
    """Three instances not in the reference set (a DP-like scale, faces of 5, 4 and 3 actions), against 50-start
    SLSQP restricted to the face, computed here."""
    g = torch.Generator().manual_seed(1919)
    A, B = -10 * torch.rand(3, 6, 6, generator=g), -10 * torch.rand(3, 6, 6, generator=g)
    F = torch.tensor([[1, 1, 1, 1, 0, 1], [0, 1, 1, 0, 1, 1], [1, 0, 0, 1, 0, 1]], dtype=torch.bool)
    v, u = solve_leader(A, B, 10.0, allowed=F)
    for i in range(3):
        best = face_slsqp_best(A[i].numpy(), B[i].numpy(), 10.0, F[i].numpy(), starts=50, seed=i)
        assert float(v[i]) >= best - 1e-9 and bool((u[i][~F[i]] == 0).all())


def test_the_linear_programs_on_a_face_are_scipys():
    """The strong Stackelberg programs with forbidden columns kept out of the basis: the best feasible value
    is scipy linprog's on the face (40 random instances), and its strategies are 0 off the face."""
    g = torch.Generator().manual_seed(7)
    A, B = torch.randn(40, 6, 6, generator=g), 3 * torch.randn(40, 6, 6, generator=g)
    F = random_faces(40, 3, keep_full_every=5)
    u, v, ok = stackelberg_lp_optima(A, B, 50, F)
    best = torch.where(ok, v, torch.full_like(v, -torch.inf)).amax(-1)
    want = torch.tensor([face_lp_value(A[i].numpy(), B[i].numpy(), F[i].numpy()) for i in range(40)])
    assert torch.allclose(best, want, atol=1e-7, rtol=0)
    assert bool((u.transpose(1, 2)[~F] == 0).all())


def test_the_projection_onto_a_face():
    """project_simplex with ``allowed``: the projection onto the face is the projection of the allowed
    coordinates onto their own simplex, 0 elsewhere; everything allowed is the plain projection to the bit."""
    g = torch.Generator().manual_seed(5)
    v = 2 * torch.randn(200, 6, generator=g)
    F = random_faces(200, 9, keep_full_every=4)
    p = project_simplex(v, F)
    assert bool((p[~F] == 0).all())
    for i in range(200):
        assert torch.allclose(p[i][F[i]], project_simplex(v[i][F[i]]), atol=1e-15, rtol=0)
    assert torch.equal(project_simplex(v, torch.ones_like(F)), project_simplex(v))


def test_the_warm_solve_stays_on_its_face():
    g = torch.Generator().manual_seed(11)
    A, B = -10 * torch.rand(30, 6, 6, generator=g), -10 * torch.rand(30, 6, 6, generator=g)
    F = random_faces(30, 4)
    cold_v, cold_u = solve_leader(A, B, 10.0, allowed=F)
    v, u, _ = solve_leader_warm(A, B + 0.01, 10.0, cold_u, allowed=F)
    assert bool((u[~F] == 0).all())
    assert torch.allclose(v, leader_objective(A, B + 0.01, u, 10.0), atol=1e-12, rtol=0)


def paper(rule="paper"):
    cfg = dataclasses.replace(ScenarioConfig(), lane_change=rule)
    t = build_tables(cfg)
    return cfg, t, keep_viable(cfg, t.next_state, arrival_goal=t.arrival_goal).at(0)


@pytest.mark.parametrize("rule", ["paper", "swept"])
def test_the_shielded_dp_never_plays_a_forbidden_action(rule):
    """On the paper's road with its real A_safe (the shield's mask): the unshielded DP of type 3's utility puts
    mass on actions after which her keep crashes at some states; the shielded one puts exactly 0 there at every
    stage (sigma = 1 and keep stages), also with a learned engagement (SPEC 17) and a trembling hand."""
    cfg, t, mask = paper(rule)
    args = (t.next_state, t.leader_reward, t.driver_reward[2], t.terminal_reward)
    plain = fse_dp(*args, cfg.sigma, cfg.lam, cfg.gamma, t.arrival_goal)
    assert bool((plain.leader_policy[:, ~mask] > 1e-6).any())
    for sigma, eps in ((cfg.sigma, 0.0), ((1.0, 0.3, 0.0, 0.8, 0.0), 0.0), (cfg.sigma, 0.05)):
        shielded = fse_dp(*args, sigma, cfg.lam, cfg.gamma, t.arrival_goal, allowed=mask, tremble=eps)
        assert bool((shielded.leader_policy[:, ~mask] == 0).all()), (sigma, eps)
        assert torch.allclose(shielded.leader_policy.sum(-1), torch.ones(5, t.num_states), atol=1e-12, rtol=0)
    # a per-stage mask: stage 3 forbids what stage 0 allows, and the DP follows each stage's
    per = mask.expand(5, -1, -1).clone()
    per[3, :, 1] = False
    shielded = fse_dp(*args, cfg.sigma, cfg.lam, cfg.gamma, t.arrival_goal, allowed=per)
    assert bool((shielded.leader_policy[:, ~mask] == 0).all()) and bool((shielded.leader_policy[3, :, 1] == 0).all())


def test_every_action_allowed_and_no_tremble_is_todays_dp_bit_for_bit():
    cfg, t, _ = paper()
    args = (t.next_state, t.leader_reward, t.driver_reward[0], t.terminal_reward, cfg.sigma, cfg.lam, cfg.gamma,
            t.arrival_goal)
    a = fse_dp(*args)
    for kw in ({"allowed": torch.ones(t.num_states, 6, dtype=torch.bool)}, {"tremble": 0.0},
               {"allowed": torch.ones(5, t.num_states, 6, dtype=torch.bool), "tremble": 0.0}):
        b = fse_dp(*args, **kw)
        for f in ("leader_value", "driver_value", "leader_policy", "driver_response"):
            assert torch.equal(getattr(a, f), getattr(b, f)), (kw, f)


def test_the_keep_stage_argmax_runs_over_the_allowed_actions():
    g = torch.Generator().manual_seed(2)
    A, B = torch.randn(50, 6, 6, generator=g), torch.randn(50, 6, 6, generator=g)
    F = random_faces(50, 6)
    vl, vf, u, y = follower_stage(A, B, 0, 10.0, allowed=F)
    masked = torch.where(F, A[..., KEEP], torch.full_like(A[..., KEEP], -torch.inf))
    a = masked.argmax(-1)
    assert torch.equal(u.argmax(-1), a) and torch.equal(vl, masked.amax(-1))
    assert torch.equal(vf, B[torch.arange(50), a, KEEP]) and bool((y[:, KEEP] == 1).all())
    with pytest.raises(ValueError, match="empty face"):
        solve_leader(A[:2], B[:2], 10.0, allowed=torch.zeros(2, 6, dtype=torch.bool))
    with pytest.raises(ValueError, match="tremble"):
        follower_stage(A, B, 1, 10.0, tremble=1.0)


def _trembling_answer(B, u, lam, s, eps):
    """Her answer (1 - eps) (s softmax(lam B^T u) + (1 - s) e_keep) + eps / mF and the entropy of its quantal part."""
    z = lam * (B.T @ u)
    q = np.exp(z - z.max())
    q /= q.sum()
    keep = np.zeros_like(q)
    keep[KEEP] = 1.0
    return (1 - eps) * (s * q + (1 - s) * keep) + eps / len(q), -(q * np.log(q)).sum()


@pytest.mark.parametrize("sigma", [(1, 1), (1, 0), (0.6, 1), (0, 0.4)])
def test_the_trembling_dp_is_the_direct_computation_on_a_tiny_game(sigma):
    """A tiny game (3 states, 2 leader actions, 3 answers, T = 2), eps = 0.15, lam = 3: her answer at every
    (t, x) is (1 - eps) (s_t y(u) + (1 - s_t) e_keep) + eps / mF; the DP's V^L_0 and V^F_0 are the expected
    returns over every path (a0, b0, a1, b1) under the DP's policy and those answers (V^F with the entropy
    bonus of her deliberate part, (1 - eps) s_t H(y)/lam); at a stage where she may decide the leader's value
    is the maximum of the objective over a fine grid of the simplex (the u of two actions), at a keep stage
    the best action against (1 - eps) e_keep + eps / mF; and eps -> 0 is the DP without a tremble."""
    g = torch.Generator().manual_seed(42)
    S, mL, mF, lam, gamma, eps = 3, 2, 3, 3.0, 0.8, 0.15
    ns = torch.randint(S, (S, mL, mF), generator=g)
    gL, gF, q = torch.randn(S, mL, mF, generator=g), torch.randn(S, mL, mF, generator=g), torch.randn(S, generator=g)
    fse = fse_dp(ns, gL, gF, q, sigma, lam, gamma, tremble=eps)
    U, Y = fse.leader_policy.numpy(), fse.driver_response.numpy()
    n, GL, GF, Q = ns.numpy(), gL.numpy(), gF.numpy(), q.numpy()
    VL, VF = [None, None, Q], [None, None, Q]
    for t in (1, 0):  # the answers, and the values by enumeration over the remaining paths
        VL[t], VF[t] = np.zeros(S), np.zeros(S)
        for x in range(S):
            A, B = GL[x] + gamma * VL[t + 1][n[x]], GF[x] + gamma * VF[t + 1][n[x]]
            y, H = _trembling_answer(B, U[t, x], lam, float(sigma[t]), eps)
            assert np.allclose(Y[t, x], y, atol=1e-12)
            VL[t][x] = U[t, x] @ A @ y
            VF[t][x] = U[t, x] @ B @ y + (1 - eps) * float(sigma[t]) * H / lam
            if float(sigma[t]) > 0:  # the leader's value is the objective's maximum over the simplex
                p = np.linspace(0, 1, 20001)
                u = np.stack([p, 1 - p], 1)  # [G, 2]
                z = lam * u @ B
                qz = np.exp(z - z.max(1, keepdims=True))
                qz /= qz.sum(1, keepdims=True)
                s_t = float(sigma[t])
                answer = (1 - eps) * (s_t * qz + (1 - s_t) * np.eye(mF)[KEEP]) + eps / mF
                best = float(((u @ A) * answer).sum(1).max())
                assert best - 1e-6 <= float(fse.leader_value[t, x]) <= best + 1e-9
            else:
                best = ((1 - eps) * A[:, KEEP] + eps * A.mean(-1)).argmax()
                assert U[t, x].tolist() == np.eye(mL)[best].tolist()
    paths_L, paths_F = np.zeros(S), np.zeros(S)
    for x in range(S):
        B0 = GF[x] + gamma * VF[1][n[x]]
        y0, H0 = _trembling_answer(B0, U[0, x], lam, float(sigma[0]), eps)
        paths_F[x] += (1 - eps) * float(sigma[0]) * H0 / lam
        for a0 in range(mL):
            for b0 in range(mF):
                p0, x1 = U[0, x, a0] * y0[b0], n[x, a0, b0]
                B1 = GF[x1] + gamma * Q[n[x1]]
                y1, H1 = _trembling_answer(B1, U[1, x1], lam, float(sigma[1]), eps)
                paths_F[x] += p0 * gamma * (1 - eps) * float(sigma[1]) * H1 / lam
                for a1 in range(mL):
                    for b1 in range(mF):
                        p1, x2 = p0 * U[1, x1, a1] * y1[b1], n[x1, a1, b1]
                        paths_L[x] += p1 * (GL[x, a0, b0] + gamma * GL[x1, a1, b1] + gamma ** 2 * Q[x2])
                        paths_F[x] += p1 * (GF[x, a0, b0] + gamma * GF[x1, a1, b1] + gamma ** 2 * Q[x2])
    assert np.allclose(fse.leader_value[0].numpy(), paths_L, atol=1e-10)
    assert np.allclose(fse.driver_value[0].numpy(), paths_F, atol=1e-10)
    near, plain = fse_dp(ns, gL, gF, q, sigma, lam, gamma, tremble=1e-9), fse_dp(ns, gL, gF, q, sigma, lam, gamma)
    assert torch.allclose(near.leader_value, plain.leader_value, atol=1e-6)
    assert torch.allclose(near.driver_value, plain.driver_value, atol=1e-6)
