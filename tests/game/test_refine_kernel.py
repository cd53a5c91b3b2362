"""Issue 30: the leader solver's refinement compiled by Numba (``[solver] kernel = "numba"``).

The same search as the tensor path (the same trial points, the same acceptance rule), held to the
solver's bars of SPEC 18 on the reference sets; its answers are its own to the bit, whatever the
thread count.
"""
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from torchstack.config import ConfigError, config_from_dict
from torchstack.game.fse import follower_stage
from torchstack.game.grid import _best_grid_points, _grid_points, _grid_values
from torchstack.game.solver import LeaderSolverOptions, leader_objective, refine_candidates, solve_leader

pytest.importorskip("numba")

DATA = Path(__file__).resolve().parents[1] / "data"
COMPILED = LeaderSolverOptions(kernel="numba")


def _grid_starts(n, seed):
    """The 8 best grid points of ``n`` random instances, as the solver's candidates: the arguments of
    :func:`refine_candidates` and the instance of each row."""
    g = torch.Generator().manual_seed(seed)
    A = -10 * torch.rand(n, 6, 6, generator=g, dtype=torch.float64)
    B = -10 * torch.rand(n, 6, 6, generator=g, dtype=torch.float64)
    grid = _grid_points(6, 10)
    f = _grid_values(A, B, grid, 10.0)
    idx = _best_grid_points(f, 8)
    inst = torch.arange(n).repeat_interleave(8)
    return (A[inst], B[inst], grid[idx.flatten()], f.gather(1, idx).flatten(), 10.0), inst


@pytest.mark.parametrize("iterations", [1, 2, 60])
def test_the_compiled_refinement_takes_the_steps_of_the_tensor_path(iterations):
    """From the same starts, one and two iterations reach the tensor path's points (to rounding:
    measured 5e-12), and the whole refinement its values (measured 2e-15): the same trial points and
    the same acceptance rule, not merely another local search."""
    args, _ = _grid_starts(50, seed=8)
    options = LeaderSolverOptions(iterations=iterations)
    u0, f0 = refine_candidates(*args, options)
    u1, f1 = refine_candidates(*args, dataclasses.replace(options, kernel="numba"))
    assert torch.allclose(f0, f1, rtol=0, atol=1e-9)
    if iterations < 60:  # later, equal values can sit at points 1e-8 apart (a flat top)
        assert torch.allclose(u0, u1, rtol=0, atol=1e-9)
    assert torch.allclose(f1, leader_objective(args[0], args[1], u1, 10.0), rtol=0, atol=1e-12)
    assert (f1 >= args[3]).all()  # monotone: never below the start


@pytest.mark.parametrize("shape", [(4, 6), (2, 5), (3, 5)])
def test_the_compiled_refinement_takes_the_same_first_step_when_the_players_have_other_action_counts(shape):
    """``A, B [N, mL, mF]`` with mL != mF (every loop bound of the kernel): one iteration from random
    starts reaches the tensor path's points. (Where mL > 2 (mF - 1) the face Hessian is rank-deficient
    and the shift-0 Newton direction is rounding noise in both paths, which then differ: not compared.)"""
    mL, mF = shape
    g = torch.Generator().manual_seed(mL * 10 + mF)
    A, B = 3 * torch.randn(60, mL, mF, generator=g, dtype=torch.float64), 3 * torch.randn(60, mL, mF, generator=g,
                                                                                          dtype=torch.float64)
    u = torch.distributions.Dirichlet(torch.ones(mL, dtype=torch.float64)).sample((60,))
    args = (A, B, u, leader_objective(A, B, u, 1.0), 1.0)
    u0, f0 = refine_candidates(*args, LeaderSolverOptions(iterations=1))
    u1, f1 = refine_candidates(*args, LeaderSolverOptions(iterations=1, kernel="numba"))
    assert torch.allclose(u0, u1, rtol=0, atol=1e-9) and torch.allclose(f0, f1, rtol=0, atol=1e-12)
    assert bool((f1 > args[3]).any())  # the step moved something


def test_the_compiled_refinement_is_the_same_for_any_thread_count_and_with_repeats_dropped():
    """Each row's arithmetic is its own: 1 and 2 threads give the same bits, and rows that meet an
    earlier row of their instance after the first step take its result, which is the result they
    would have reached themselves."""
    import numba
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("one CPU: nothing to compare")
    args, inst = _grid_starts(40, seed=3)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = refine_candidates(*args, COMPILED)
        torch.set_num_threads(2)
        two = refine_candidates(*args, COMPILED)
    finally:
        torch.set_num_threads(threads)
    grouped = refine_candidates(*args, COMPILED, groups=inst)
    assert torch.equal(one[0], two[0]) and torch.equal(one[1], two[1])
    assert torch.equal(one[0], grouped[0]) and torch.equal(one[1], grouped[1])


def test_the_compiled_solver_reaches_slsqp_on_the_3200_reference_instances():
    """SPEC 18's bar on the reference set (benchmarks/leader_reference.py): never short of 150-start
    SLSQP by more than 1e-9, nor of the best reference by 1e-4; the value is the objective at the
    strategy, which lies on the simplex."""
    ref = np.load(DATA / "leader_reference.npz")
    A, B = torch.from_numpy(ref["A"]).double(), torch.from_numpy(ref["B"]).double()
    v, u = solve_leader(A, B, float(ref["lam"]), COMPILED)
    short = ref["slsqp"] - v.numpy()
    assert short.max() <= 1e-9, f"instance {int(short.argmax())} short of SLSQP by {short.max():.3g}"
    assert (v.numpy() - ref["reference"]).min() >= -1e-4
    assert torch.allclose(u.sum(-1), torch.ones(len(v), dtype=torch.float64), atol=1e-12) and bool((u >= 0).all())
    assert torch.allclose(v, leader_objective(A, B, u, float(ref["lam"])), atol=1e-12, rtol=0)


def test_the_compiled_solver_reaches_slsqp_at_other_lambdas_and_on_the_mixture():
    """The same bar on the 600 instances at lam = 1, 30, 100, 1000 (the strong Stackelberg strategies
    as candidates from lam = 20), never above the strong Stackelberg LP value (+1e-6) from lam = 30,
    and on the 400 instances of SPEC 17's mixture subproblem."""
    from torchstack.game.stackelberg_lp import stackelberg_lp_optima
    ref = np.load(DATA / "leader_reference_lambdas.npz")
    for lam in (1.0, 30.0, 100.0, 1000.0):
        m = ref["lam"] == lam
        A, B = torch.from_numpy(ref["A"][m]).double(), torch.from_numpy(ref["B"][m]).double()
        v, _ = solve_leader(A, B, lam, COMPILED)
        assert (ref["slsqp"][m] - v.numpy()).max() <= 1e-9, lam
        if lam >= 30:  # SPEC 18's LP bound: where the response is sharp, never above the strong Stackelberg
            _, v_lp, ok = stackelberg_lp_optima(A, B, 50)  # value (at lam = 1 and 10 the quantal one exceeds it)
            bound = torch.where(ok, v_lp, torch.full_like(v_lp, -torch.inf)).amax(-1)
            assert float((v - bound).max()) <= 1e-6, lam
    ref = np.load(DATA / "leader_reference_engagement.npz")
    A, B, s = torch.from_numpy(ref["A"]).double(), torch.from_numpy(ref["B"]).double(), ref["s"]
    v = np.array([float(follower_stage(A[i], B[i], float(s[i]), float(ref["lam"]), COMPILED)[0])
                  for i in range(len(s))])
    assert (ref["slsqp"] - v).max() <= 1e-9


def test_the_kernel_is_chosen_in_the_solver_table_and_checked_there(monkeypatch):
    """``[solver] kernel`` reaches the solver's options; a kernel it does not know is one line naming
    the key, and so is Numba missing, where a solver is made (a checkpoint trained with it still loads,
    and ``--set solver.kernel=torch`` runs it)."""
    config = config_from_dict({"solver": {"kernel": "numba"}})
    assert LeaderSolverOptions.from_config(config.solver).kernel == "numba"
    assert LeaderSolverOptions.from_config(config_from_dict({}).solver).kernel == "torch"
    with pytest.raises(ConfigError, match=r"^solver\.kernel: expected one of 'torch', 'numba', got 'cuda'$"):
        config_from_dict({"solver": {"kernel": "cuda"}})
    import importlib.util
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "numba" else find_spec(name, *a))
    config = config_from_dict({"solver": {"kernel": "numba"}})  # loads
    with pytest.raises(ConfigError, match=r"^solver\.kernel = 'numba' needs Numba.*pip install -e \.\[fast\]") as e:
        LeaderSolverOptions.from_config(config.solver)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="kernel"):
        LeaderSolverOptions(kernel="Numba")
