"""SPEC 4: quantal response, the leader subproblem, the batched FSE DP and the driver's best response."""
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

import torchstack
from torchstack.game.fse import composite, driver_best_response, driver_value, fse_dp, quantal_response
from torchstack.game.grid import _best_grid_points
from torchstack.game.solver import (
    LeaderSolverOptions,
    leader_derivatives,
    leader_objective,
    project_simplex,
    solve_leader,
)


def _dp_instances(tables, n_per_stage, seed):
    """Leader-subproblem instances taken from the paper's DP (composites at t = 0 and t = 3)."""
    c = tables.config
    r = fse_dp(tables.next_state, tables.leader_reward, tables.driver_reward, tables.terminal_reward,
               c.sigma, c.lam, c.gamma)
    g = torch.Generator().manual_seed(seed)
    out = []
    for k, t in itertools.product(range(5), (0, 3)):
        A = composite(tables.leader_reward, r.leader_value[k, t + 1], tables.next_state, c.gamma)
        B = composite(tables.driver_reward[k], r.driver_value[k, t + 1], tables.next_state, c.gamma)
        for s in torch.randperm(90, generator=g)[:n_per_stage]:
            out.append((A[s], B[s]))
    return out


def _random_instances(n, seed, scale=3.0, m=6):
    g = torch.Generator().manual_seed(seed)
    return [(scale * torch.randn(m, m, generator=g), scale * torch.randn(m, m, generator=g)) for _ in range(n)]


def _check_against_slsqp(instances, lam=10.0):
    from slsqp_reference import slsqp_best
    A = torch.stack([a for a, _ in instances])
    B = torch.stack([b for _, b in instances])
    v, u = solve_leader(A, B, lam)
    assert torch.allclose(u.sum(-1), torch.ones(len(instances))) and (u >= 0).all()
    assert torch.allclose(v, leader_objective(A, B, u, lam))
    short = []
    for i, (a, b) in enumerate(instances):
        ref = slsqp_best(a.numpy(), b.numpy(), lam, starts=150, seed=i)
        if v[i].item() < ref - 1e-4:
            short.append((i, v[i].item(), ref))
    assert not short, f"solver fell short of 150-start SLSQP on {len(short)} instances: {short[:5]}"


def test_quantal_response_maximizes_the_regularized_objective():
    g = torch.Generator().manual_seed(0)
    lam = 10.0
    for _ in range(20):
        B = torch.randn(6, 6, generator=g)
        u = torch.rand(6, generator=g)
        u = u / u.sum()
        y = quantal_response(B, u, lam)
        J = lambda yy: u @ B @ yy - (yy * torch.log(yy.clamp(min=1e-300))).sum() / lam  # noqa: E731
        assert torch.isclose(J(y), driver_value(B, u, lam), atol=1e-12)
        for _ in range(50):  # random points and small perturbations of y on the simplex
            z = torch.rand(6, generator=g) ** 3
            assert J(z / z.sum()) <= J(y) + 1e-12
            p = (y + 1e-3 * torch.randn(6, generator=g)).clamp(min=1e-12)
            assert J(p / p.sum()) <= J(y) + 1e-12


def test_project_simplex_matches_brute_force():
    g = torch.Generator().manual_seed(1)
    v = 2 * torch.randn(500, 4, generator=g)
    p = project_simplex(v)
    assert torch.allclose(p.sum(-1), torch.ones(500)) and (p >= 0).all()
    # optimality (KKT): p = max(v - theta, 0) for a common theta; nothing on the simplex is closer
    for i in range(20):
        z = torch.rand(2000, 4, generator=g)
        z = z / z.sum(-1, keepdim=True)
        assert ((z - v[i]).norm(dim=-1) >= (p[i] - v[i]).norm() - 1e-12).all()


@pytest.mark.parametrize("m, resolution", [(2, 4000), (3, 300)])
def test_solver_beats_exhaustive_fine_grid(m, resolution):
    from torchstack.game.grid import _grid_points
    grid = _grid_points(m, resolution)
    for A, B in _random_instances(40, seed=m, m=m):
        v, u = solve_leader(A, B, 10.0)
        best = leader_objective(A.expand(len(grid), m, m), B.expand(len(grid), m, m), grid, 10.0).max()
        assert v >= best - 1e-6


@pytest.mark.slow  # among the slowest of the default suite (which ran 11.7 min on a fresh clone today; target 5 min)
def test_solver_at_least_multistart_slsqp():
    """The quality bar of SPEC 4 on random and DP-derived instances (reduced count; see the slow test)."""
    pytest.importorskip("scipy")
    tables = torchstack.build_tables()
    _check_against_slsqp(_random_instances(20, seed=5) + _dp_instances(tables, 2, seed=6))


@pytest.mark.slow
def test_solver_at_least_multistart_slsqp_many():
    pytest.importorskip("scipy")
    tables = torchstack.build_tables()
    _check_against_slsqp(_random_instances(150, seed=7) + _random_instances(50, seed=8, scale=10)
                         + _dp_instances(tables, 10, seed=9))


# issue 13: an instance whose 8 best grid points all sit in one basin; 150-start SLSQP reaches -2.95571
ISSUE_13_A = [[-1.184381927602326, -8.25751901721305, -0.20834076500213738, -9.463023291871393, -8.857210376099736,
               -4.731235455561137],
              [-6.297828609025727, -9.51949522243773, -7.702080428703876, -3.2743920362143286, -8.659006452974898,
               -8.217354248058957],
              [-8.656454325689957, -9.020855065381776, -5.858182725844032, -3.2703395883893114, -6.040025326929898,
               -8.630903758468607],
              [-1.4583141684822953, -1.3849369724819138, -9.99660323796532, -3.0174077717857903, -6.815826246364769,
               -9.939471749040976],
              [-7.908526547872708, -0.02863066784042245, -3.7457018723664426, -3.6057875727873623, -3.112901305819208,
               -4.713928120483731],
              [-4.87151054622878, -1.081249684132144, -7.260547800056952, -8.535282755190927, -2.4581952317497358,
               -9.630172611186858]]
ISSUE_13_B = [[-4.0642716488322375, -3.4676092375378653, -9.676997187694504, -9.61789211351163, -4.005191230523256,
               -1.9752613577392275],
              [-2.031429509551146, -8.936589689012619, -1.3398227151250275, -6.751002596882535, -3.4409042025338943,
               -6.052492484510697],
              [-3.5472087832852264, -3.1698885522961726, -3.1743126170370495, -9.314110971584025, -9.753974277636965,
               -0.06106920961356122],
              [-5.302865390316697, -5.254779438002442, -2.1462557795610158, -0.20253786762505, -2.458074446236326,
               -6.299154476004391],
              [-5.692237000708186, -6.379533670162441, -1.5572140246403054, -2.032697586285236, -1.4008571609404896,
               -2.6170999669312476],
              [-1.455996634698521, -6.91234741970734, -3.127359341179894, -1.437268297417319, -9.767362692068058,
               -0.6944347928421524]]


def test_solver_finds_the_basin_of_issue_13():
    """The default solver also refines other grid local maxima (one per basin), and one leads to -2.95571."""
    v, _ = solve_leader(torch.tensor(ISSUE_13_A), torch.tensor(ISSUE_13_B), 10.0)
    assert float(v) >= -2.95571 - 1e-4


def test_the_best_grid_points_miss_the_basin_of_issue_13():
    """The solver before issue 13 (the 8 best grid points, all in one basin) stops at e_3, -3.01741;
    the basin is reached once more of them are refined (16)."""
    A, B = torch.tensor(ISSUE_13_A), torch.tensor(ISSUE_13_B)
    v8, u8 = solve_leader(A, B, 10.0, LeaderSolverOptions(basins=0))
    assert abs(float(v8) + 3.01741) < 1e-5 and torch.allclose(u8, torch.eye(6)[3])
    v16, _ = solve_leader(A, B, 10.0, LeaderSolverOptions(basins=0, top_k=16))
    assert float(v16) >= -2.95571 - 1e-4


REFERENCE = Path(__file__).resolve().parents[1] / "data" / "leader_reference.npz"


@pytest.mark.parametrize("settings", [{}, {"tolerance": 1e-9, "grid_dtype": torch.float32}], ids=["default", "fast"])
def test_solver_reaches_the_reference_maximum_on_3200_instances(settings):
    """Issue 13: on every instance of the reference set (random, sharp, and DP-derived from the
    paper's and the four-lane scenario; benchmarks/leader_reference.py), the value is at least the
    best of 150-start SLSQP and a heavy multistart run, less 1e-4, and it is the objective at the
    returned strategy, which lies on the simplex. Also with issue 20's faster settings (float32
    grid values, stopping tolerance 1e-9; not the default: results move)."""
    ref = np.load(REFERENCE)
    A, B = torch.from_numpy(ref["A"]).double(), torch.from_numpy(ref["B"]).double()
    assert A.shape == (3200, 6, 6) and set(ref["family"].tolist()) == {0, 1, 2, 3}
    v, u = solve_leader(A, B, float(ref["lam"]), LeaderSolverOptions(**settings))
    gap = v.numpy() - ref["reference"]
    worst = int(gap.argmin())
    assert gap.min() >= -1e-4, f"instance {worst} ({ref['families'][ref['family'][worst]]}) short by {-gap.min():.3g}"
    assert torch.allclose(u.sum(-1), torch.ones(3200), atol=1e-12) and bool((u >= 0).all())
    assert torch.allclose(v, leader_objective(A, B, u, float(ref["lam"])), atol=1e-12, rtol=0)


@pytest.mark.slow  # among the slowest of the default suite (which ran 11.7 min on a fresh clone today; target 5 min)
def test_float32_grid_values_change_no_value_and_no_meta_iteration(paper_tables):
    """Issue 20: the option of float32 grid values (which only pick the candidates). On the
    reference set the values equal those of the float64 grid to 1e-9 (measured: 5e-13), and ten
    meta iterations of the paper's tabular model give the float64 grid's utility (bit for bit on
    this machine; the grid's rounding changes which near-tied grid points are candidates, not
    where they climb)."""
    from torchstack.learn.data import generate_dataset
    from torchstack.learn.meta import initial_meta_utility, meta_iteration
    ref = np.load(REFERENCE)
    A, B = torch.from_numpy(ref["A"]).double(), torch.from_numpy(ref["B"]).double()
    v32, _ = solve_leader(A, B, float(ref["lam"]), LeaderSolverOptions(grid_dtype=torch.float32))
    v64, _ = solve_leader(A, B, float(ref["lam"]))
    assert (v32 - v64).abs().max() <= 1e-9 * v64.abs().clamp(min=1.0).max()
    d = generate_dataset(paper_tables, 20, seed=3)
    g0 = initial_meta_utility(paper_tables, 10.0, torch.Generator().manual_seed(3))
    out = []
    for options in (LeaderSolverOptions(grid_dtype=torch.float32), LeaderSolverOptions()):
        g, gen = g0, torch.Generator().manual_seed(4)
        for _ in range(10):
            ks = torch.randint(5, (5,), generator=gen).tolist()
            tr = [d.of_trees(k, torch.randperm(20, generator=gen)[:8]) for k in ks]
            g, _ = meta_iteration(paper_tables, g, tr, tr, 0.01, 0.04, options=options)
        out.append(g)
    assert not torch.equal(out[0], g0) and torch.allclose(out[0], out[1], atol=1e-9, rtol=0)  # here: equal


def test_chunks_of_instances_change_no_bit_of_the_answer(monkeypatch):
    """Issue 30: the solver works on chunks of instances (small temporaries); each instance's
    arithmetic is its own, so chunks of 37 give the answers of one chunk of all 300, bit for bit."""
    import torchstack.game.solver as solver
    g = torch.Generator().manual_seed(12)
    A, B = 3 * torch.randn(300, 6, 6, generator=g, dtype=torch.float64), 3 * torch.randn(300, 6, 6, generator=g,
                                                                                         dtype=torch.float64)
    monkeypatch.setattr(solver, "_CHUNK", 1000)
    whole = solve_leader(A, B, 10.0)
    monkeypatch.setattr(solver, "_CHUNK", 37)
    chunked = solve_leader(A, B, 10.0)
    assert torch.equal(whole[0], chunked[0]) and torch.equal(whole[1], chunked[1])


def test_candidates_that_meet_take_the_same_result():
    """Refinement with ``groups``: a candidate whose first step lands where an earlier one of its
    instance landed stops and takes that one's result, which is the result it would have reached."""
    from torchstack.game.grid import _best_grid_points, _grid_points, _grid_values
    from torchstack.game.solver import refine_candidates
    g = torch.Generator().manual_seed(8)
    A, B = -10 * torch.rand(30, 6, 6, generator=g), -10 * torch.rand(30, 6, 6, generator=g)
    grid = _grid_points(6, 10)
    f = _grid_values(A, B, grid, 10.0)
    idx = _best_grid_points(f, 8)
    inst = torch.arange(30).repeat_interleave(8)
    args = (A[inst], B[inst], grid[idx.flatten()], f.gather(1, idx).flatten(), 10.0)
    u0, f0 = refine_candidates(*args)
    u1, f1 = refine_candidates(*args, groups=inst)
    assert torch.equal(u0, u1) and torch.allclose(f0, f1, rtol=0, atol=1e-12)  # values: to rounding (batching)


def test_candidates_are_the_best_points_and_other_grid_local_maxima():
    """Candidates: the 8 best grid points (as before issue 13), then the 4 best other grid points
    among the 64 best that are at least as good as their 30 grid neighbours (brute force)."""
    from torchstack.game.grid import _best_grid_points, _grid_points, _grid_values, basin_candidates, grid_neighbours
    g = torch.Generator().manual_seed(4)
    A, B = -10 * torch.rand(40, 6, 6, generator=g), -30 * torch.rand(40, 6, 6, generator=g)
    grid = _grid_points(6, 10)
    f = _grid_values(A, B, grid, 10.0)
    idx, keep = basin_candidates(f, grid_neighbours(6, 10), 8, 4, 64)
    assert torch.equal(idx[:, :8], _best_grid_points(f, 8)) and bool(keep[:, :8].all())
    near = (torch.cdist(grid, grid, p=1) - 0.2).abs() < 1e-9  # one step of 1/10 from one coordinate to another
    found = 0
    for i in range(40):
        top = torch.topk(f[i], 64).indices.tolist()
        maxima = [c for c in top[8:] if bool((f[i, c] >= f[i][near[c]]).all())]
        assert sorted(idx[i, 8:][keep[i, 8:]].tolist()) == sorted(maxima[:4])
        found += len(maxima) > 0
    assert found >= 10  # the case is exercised: sharp instances often have several basins


def test_leader_derivatives_match_autograd():
    """The closed-form gradient and Hessian that the refinement's Newton steps use."""
    from torch.func import grad, jacrev
    g = torch.Generator().manual_seed(21)
    A, B = 3 * torch.randn(12, 6, 6, generator=g), 3 * torch.randn(12, 6, 6, generator=g)
    u = torch.softmax(2 * torch.randn(12, 6, generator=g), -1)
    f, gr, H = leader_derivatives(A, B, u, 10.0)
    fn = lambda ui, a, b: leader_objective(a, b, ui, 10.0)  # noqa: E731
    for i in range(12):
        assert torch.allclose(f[i], fn(u[i], A[i], B[i]), atol=1e-12)
        assert torch.allclose(gr[i], grad(fn)(u[i], A[i], B[i]), atol=1e-9)
        Hi = jacrev(grad(fn))(u[i], A[i], B[i])  # reverse over reverse
        assert torch.allclose(H[i], Hi, atol=1e-9 * max(1.0, float(Hi.abs().max())))
        assert torch.allclose(H[i], H[i].T, atol=1e-9)


def test_grid_candidates_are_the_stable_sort_top_k():
    """The exact compound key picks what a stable descending sort would, ties included."""
    g = torch.Generator().manual_seed(22)
    f = torch.round(torch.randn(50, 3003, generator=g) * 4) / 4  # many exact ties
    f[:5] = 1.0  # all tied
    f[5:10] *= 1 + 1e-14 * torch.rand(5, 3003, generator=g)  # near-ties below the 1e-12 tie key
    for k in (1, 8, 40):
        scale = 1e-12 * f.abs().amax(-1, keepdim=True).clamp(min=1.0)
        want = torch.sort(torch.round(f / scale), dim=-1, descending=True, stable=True).indices[:, :k]
        assert torch.equal(_best_grid_points(f, k), torch.sort(want, dim=-1).values)


def test_each_refinement_step_kind_is_needed():
    """The face and Newton steps are what make 60 iterations enough (docs/solver.md): without
    them the solver falls short of the default on some of these instances."""
    inst = _random_instances(60, seed=23) + _dp_instances(torchstack.build_tables(), 4, seed=24)
    A = torch.stack([a for a, _ in inst])
    B = torch.stack([b for _, b in inst])
    v, u = solve_leader(A, B, 10.0)
    assert torch.allclose(u.sum(-1), torch.ones(len(inst))) and (u >= 0).all()
    v_grad_only, _ = solve_leader(A, B, 10.0, LeaderSolverOptions(face_fractions=(), newton_shifts=()))
    assert (v >= v_grad_only - 1e-9 * v.abs().clamp(min=1.0)).all()  # to the stopping tolerance
    assert (v > v_grad_only + 1e-7).any()


def test_solver_is_deterministic_and_batch_independent():
    inst = _random_instances(30, seed=11) + _dp_instances(torchstack.build_tables(), 3, seed=12)
    A = torch.stack([a for a, _ in inst])
    B = torch.stack([b for _, b in inst])
    v1, u1 = solve_leader(A, B, 10.0)
    v2, u2 = solve_leader(A.clone(), B.clone(), 10.0)
    assert torch.equal(v1, v2) and torch.equal(u1, u2)
    for i in (0, 7, 40):
        vi, ui = solve_leader(A[i], B[i], 10.0)
        assert torch.allclose(vi, v1[i], atol=1e-12, rtol=0) and torch.allclose(ui, u1[i], atol=1e-9)
    # ties: identical columns for two leader actions -> the earlier grid point wins, every time
    At = torch.zeros(6, 6)
    At[0] = At[1] = 1.0
    v, u = solve_leader(At, torch.zeros(6, 6), 10.0)
    assert torch.isclose(v, torch.tensor(1.0)) and u[0] == 1.0


def test_equal_instances_are_solved_once_with_the_same_answer(monkeypatch):
    """Issue 20: a batch that repeats instances (as the planner's DP stages do) solves each once;
    every row gets its instance's answer, the one the batch without repeats gives, bit for bit."""
    inst = _random_instances(6, seed=21) + _dp_instances(torchstack.build_tables(), 2, seed=22)
    A0, B0 = torch.stack([a for a, _ in inst]), torch.stack([b for _, b in inst])
    v0, u0 = solve_leader(A0, B0, 10.0)
    pick = torch.tensor([3, 0, 3, 7, 1, 0, 0, 5, 2, 4, 6, 7, 3])  # every instance, some several times
    import torchstack.game.grid as grid
    sizes = []
    grid_values = grid._grid_values
    monkeypatch.setattr(grid, "_grid_values", lambda A, *a, **k: sizes.append(A.shape[0]) or grid_values(A, *a, **k))
    v, u = solve_leader(A0[pick], B0[pick], 10.0)
    assert sizes == [8]
    assert torch.equal(v, v0[pick]) and torch.equal(u, u0[pick])


def _loop_dp(tables, driver_reward, arrival=None, policy=None):
    """A plain per-state loop of SPEC 4, written independently of the batched DP.

    The composites, the sigma logic and the values are computed state by state; the leader
    subproblem (tested on its own above) is solved once per stage for the stacked instances.
    Its maximizer can be nearly non-unique (flat optima: values equal to 1e-11 at strategies
    1e-4 apart), and V^F depends on which maximizer is played, so V^F is computed with the
    leader strategies ``policy [T, S, mL]`` of the DP under test; V^L uses the loop's own solve.
    """
    c = tables.config
    S, mL, mF = tables.next_state.shape
    q = tables.terminal_reward
    VL, VF = q.clone(), q.clone()
    out_L, out_F = [VL], [VF]
    for t in reversed(range(c.horizon)):
        As, Bs = torch.empty(S, mL, mF), torch.empty(S, mL, mF)
        for s in range(S):
            for a in range(mL):
                for b in range(mF):
                    x2 = tables.next_state[s, a, b]
                    As[s, a, b] = tables.leader_reward[s, a, b] + c.gamma * VL[x2]
                    Bs[s, a, b] = driver_reward[s, a, b] + c.gamma * VF[x2]
        if c.sigma[t]:
            values, strategies = solve_leader(As, Bs, c.lam)
        nl, nf = torch.empty(S), torch.empty(S)
        for s in range(S):
            A, B = As[s], Bs[s]
            if c.sigma[t]:
                nl[s] = values[s]
                u = policy[t, s]
                y = torch.softmax(c.lam * (B.T @ u), 0)
                assert abs(u @ A @ y - values[s]) < 1e-9  # the DP's strategy is optimal too
                nf[s] = u @ B @ y - (y * torch.log(y)).sum() / c.lam
            else:
                a_star = max(range(mL), key=lambda a: (A[a, 0].item(), -a))
                nl[s], nf[s] = A[a_star, 0], B[a_star, 0]
        if arrival is not None:
            nl[arrival] = nf[arrival] = q[arrival]
        VL, VF = nl, nf
        out_L.insert(0, VL)
        out_F.insert(0, VF)
    return torch.stack(out_L), torch.stack(out_F)


@pytest.mark.parametrize("which", ["paper", "second", "arrival"])
def test_batched_dp_equals_per_state_loop(which, second_scenario):
    cfg = {"paper": torchstack.ScenarioConfig(), "second": second_scenario,
           "arrival": torchstack.ScenarioConfig(goal_reward="arrival")}[which]
    tables = torchstack.build_tables(cfg)
    k = 4  # type 5
    arrival = tables.arrival_goal
    r = fse_dp(tables.next_state, tables.leader_reward, tables.driver_reward[k], tables.terminal_reward,
               cfg.sigma, cfg.lam, cfg.gamma, arrival)
    VL, VF = _loop_dp(tables, tables.driver_reward[k], arrival, r.leader_policy)
    assert r.leader_value.shape == (cfg.horizon + 1, cfg.num_states)
    assert r.leader_policy.shape == (cfg.horizon, cfg.num_states, 6)
    np.testing.assert_allclose(r.leader_value.numpy(), VL.numpy(), atol=1e-9, rtol=0)
    np.testing.assert_allclose(r.driver_value.numpy(), VF.numpy(), atol=1e-9, rtol=0)
    off = [t for t in range(cfg.horizon) if not cfg.sigma[t]]
    assert (r.driver_response[off, :, 0] == 1).all()  # the driver plays keep where sigma = 0
    if arrival is not None:
        assert (r.leader_value[:, arrival] == cfg.terminal_reward).all()


def test_dp_batches_over_types():
    tables = torchstack.build_tables()
    c = tables.config
    args = (c.sigma, c.lam, c.gamma)
    both = fse_dp(tables.next_state, tables.leader_reward, tables.driver_reward[[1, 3]], tables.terminal_reward, *args)
    for i, k in enumerate((1, 3)):
        one = fse_dp(tables.next_state, tables.leader_reward, tables.driver_reward[k], tables.terminal_reward, *args)
        assert torch.allclose(both.leader_value[i], one.leader_value, atol=1e-12)


def test_best_response_to_the_equilibrium_policy_reproduces_the_driver_values():
    tables = torchstack.build_tables()
    c = tables.config
    r = fse_dp(tables.next_state, tables.leader_reward, tables.driver_reward[2], tables.terminal_reward,
               c.sigma, c.lam, c.gamma)
    V, y = driver_best_response(tables.next_state, tables.driver_reward[2], tables.terminal_reward,
                                r.leader_policy, c.sigma, c.lam, c.gamma)
    assert torch.allclose(V, r.driver_value, atol=1e-10)
    assert torch.allclose(y, r.driver_response, atol=1e-10)


def test_value_tends_to_the_strong_stackelberg_value_from_below():
    """Issue 20, a known answer no code of this package computes: as lam grows, the quantal
    response tends to the best response and the leader's value tends, from below, to the strong
    Stackelberg value of the same (A, B), computed by the multiple linear programs of Conitzer and
    Sandholm (one scipy linprog per driver action, tests/slsqp_reference.py)."""
    from slsqp_reference import strong_stackelberg
    g = torch.Generator().manual_seed(60)
    A = torch.randn(60, 6, 6, generator=g, dtype=torch.float64)
    B = 3 * torch.randn(60, 6, 6, generator=g, dtype=torch.float64)
    lp = torch.tensor([strong_stackelberg(A[i].numpy(), B[i].numpy())[0] for i in range(60)])
    gaps = []
    for lam in (10.0, 100.0, 1000.0):
        gap = solve_leader(A, B, lam)[0] - lp
        # from below, up to the weight that y(u) puts on responses better for the leader than the best
        # response (not a bound: with one leader action the value is above; here at most 4.2e-7)
        assert float(gap.max()) <= 1e-6
        gaps.append(float(gap.mean()))
    # measured: -0.090, -0.014, -0.0015: about 1/lam
    assert gaps[0] < gaps[1] < gaps[2] and -0.15 < gaps[0] < -0.04 and -0.003 < gaps[2] < 0


@pytest.mark.parametrize("mL, mF", [(6, 6), (4, 6), (6, 3)])
def test_batched_lp_optima_match_scipy_linprog(mL, mF):
    """The solver's strong Stackelberg candidates (a batched simplex method in torch) have the
    optimal values of scipy's linprog, program by program, and are feasible where it is; also where
    the players have other numbers of actions (mL < mF - 1 failed before issue 30's review)."""
    from scipy.optimize import linprog

    from torchstack.game.stackelberg_lp import stackelberg_lp_optima
    g = torch.Generator().manual_seed(61)
    A = torch.randn(40, mL, mF, generator=g, dtype=torch.float64)
    B = 3 * torch.randn(40, mL, mF, generator=g, dtype=torch.float64)
    A[:20] = -10 * torch.rand(20, mL, mF, generator=g, dtype=torch.float64)  # and the reference set's families
    B[:20] = -30 * torch.rand(20, mL, mF, generator=g, dtype=torch.float64)
    u, v, ok = stackelberg_lp_optima(A, B)
    assert torch.allclose(u.sum(-1)[ok], torch.ones(int(ok.sum()), dtype=torch.float64)) and bool((u >= 0).all())
    for i in range(40):
        a, b = A[i].numpy(), B[i].numpy()
        for j in range(mF):
            o = [k for k in range(mF) if k != j]
            r = linprog(-a[:, j], A_ub=(b[:, o] - b[:, [j]]).T, b_ub=np.zeros(mF - 1), A_eq=np.ones((1, mL)),
                        b_eq=[1.0],
                        bounds=[(0, None)] * mL, method="highs")
            assert bool(ok[i, j]) == (r.status == 0), (i, j)
            if r.status == 0:
                assert abs(float(v[i, j]) + r.fun) < 1e-7, (i, j)


REFERENCE_LAMBDAS = Path(__file__).resolve().parents[1] / "data" / "leader_reference_lambdas.npz"


@pytest.mark.parametrize("lam", [1.0, 30.0, 100.0, 1000.0])
def test_solver_reaches_the_reference_maximum_at_other_lambdas(lam):
    """Issue 20: the quality bar at every lam a config accepts, not only the paper's 10: 150
    instances at each of lam = 1, 30, 100, 1000 (benchmarks/leader_reference.py --lambdas), whose
    reference also polishes the strong Stackelberg strategies with SLSQP."""
    ref = np.load(REFERENCE_LAMBDAS)
    assert sorted(set(ref["lam"].tolist())) == [1.0, 30.0, 100.0, 1000.0]
    m = ref["lam"] == lam
    A, B = torch.from_numpy(ref["A"][m]).double(), torch.from_numpy(ref["B"][m]).double()
    v, u = solve_leader(A, B, lam)
    gap = v.numpy() - ref["reference"][m]
    assert torch.allclose(u.sum(-1), torch.ones(int(m.sum())), atol=1e-12) and bool((u >= 0).all())
    assert gap.min() >= -1e-4, f"lam {lam}: instance {int(gap.argmin())} short by {-gap.min():.3g}"
