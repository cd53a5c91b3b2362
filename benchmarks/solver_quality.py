#!/usr/bin/env python3
"""Quality and speed of the leader-subproblem solver settings (docs/solver.md).

    python benchmarks/solver_quality.py            # needs scipy; about 5 minutes on 2 cores

Three yardsticks:
* the 3,200 instances of ``tests/data/leader_reference.npz`` (``benchmarks/leader_reference.py``:
  random, sharp and DP-derived from two scenarios, each against the best of 150-start SLSQP and a
  heavy run): short by more than 1e-4;
* 140 instances against the best of 150 random-start SLSQP solves (the paper's method, SPEC 4's
  bar): 60 random (A, B ~ 3 N(0,1)) and 80 from the paper's DP (all five types, t = 0 and 3).
* 1,780 instances against a much heavier run of the same solver (grid 1/13, top 32, 300
  iterations): every state of the DP of the five true types and of the initial meta utility at
  t = 0 and 3 (1,080), 500 random at scale 3 and 200 at scale 10 (sharper than any DP instance).
For each setting: instances short by more than 1e-4 (reference set, SLSQP) or 1e-9 (heavy run),
the worst gap, the candidates refined per instance (mean, on the reference set), refinement
iterations, and ms per batch of the 90 states of one DP stage (the median of 15 rounds in which
every setting is timed in turn).
"""
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

SETTINGS = {
    "default (the 8 best grid points, and up to 4 other local maxima among the 128 best)": {},
    "the 8 best grid points (the solver before issue 13)": dict(basins=0),
    "the 16 best grid points": dict(basins=0, top_k=16),
    "other local maxima among the 64 best": dict(pool=64),
    "other local maxima among the 256 best": dict(pool=256),
    "at most 1 other local maximum": dict(basins=1),
    "at most 8 other local maxima": dict(basins=8),
    "grid 1/8": dict(resolution=8),
    "gradient steps only (the first solver, 60 iterations)": dict(face_fractions=(), newton_shifts=()),
    "no Newton steps": dict(newton_shifts=()),
    "no face steps": dict(face_fractions=()),
    "Newton without shifts": dict(newton_shifts=(0.0,)),
    "at most 12 iterations": dict(iterations=12),
}


def dp_stage_instances(tables, utilities):
    """Every state's (A, B) at t = 0 and t = 3 of the DP with each driver utility: [n, 90, 6, 6]."""
    from torchstack.game.fse import composite, fse_dp
    c = tables.config
    r = fse_dp(tables.next_state, tables.leader_reward, utilities, tables.terminal_reward, c.sigma, c.lam, c.gamma)
    As, Bs = [], []
    for k in range(utilities.shape[0]):
        for tt in (0, 3):
            As.append(composite(tables.leader_reward, r.leader_value[k, tt + 1], tables.next_state, c.gamma))
            Bs.append(composite(utilities[k], r.driver_value[k, tt + 1], tables.next_state, c.gamma))
    return torch.stack(As), torch.stack(Bs)


def slsqp_instances(tables):
    g = torch.Generator().manual_seed(1)
    A = 3 * torch.randn(60, 6, 6, generator=g)
    B = 3 * torch.randn(60, 6, 6, generator=g)
    As, Bs = dp_stage_instances(tables, tables.driver_reward)
    pick = torch.stack([torch.randperm(90, generator=g)[:8] for _ in range(As.shape[0])])
    rows = torch.arange(As.shape[0])[:, None].expand_as(pick)
    return torch.cat([A, As[rows, pick].reshape(-1, 6, 6)]), torch.cat([B, Bs[rows, pick].reshape(-1, 6, 6)])


def corpus(tables):
    from torchstack.config import TrainConfig
    from torchstack.learn.meta import initial_meta_utility
    g0 = initial_meta_utility(tables, TrainConfig().init_noise, torch.Generator().manual_seed(tables.config.seed))
    As, Bs = dp_stage_instances(tables, torch.cat([tables.driver_reward, g0[None]]))
    g = torch.Generator().manual_seed(5)
    parts_A = [As.reshape(-1, 6, 6), 3 * torch.randn(500, 6, 6, generator=g)]
    parts_B = [Bs.reshape(-1, 6, 6), 3 * torch.randn(500, 6, 6, generator=g)]
    parts_A.append(10 * torch.randn(200, 6, 6, generator=g))
    parts_B.append(10 * torch.randn(200, 6, 6, generator=g))
    return torch.cat(parts_A), torch.cat(parts_B), As[0], Bs[0]


def main():
    torch.set_default_dtype(torch.float64)
    from slsqp_reference import slsqp_best

    import torchstack
    import torchstack.game.solver as game
    from torchstack.game.solver import LeaderSolverOptions, solve_leader
    tables = torchstack.build_tables()
    A1, B1 = slsqp_instances(tables)
    t0 = time.time()
    ref1 = np.array([slsqp_best(A1[i].numpy(), B1[i].numpy(), 10.0, 150, seed=i) for i in range(A1.shape[0])])
    print(f"{A1.shape[0]} instances: 150-start SLSQP took {(time.time() - t0) / A1.shape[0] * 1000:.0f} ms per instance")
    A2, B2, A90, B90 = corpus(tables)
    t0 = time.time()
    ref2, _ = solve_leader(A2, B2, 10.0, LeaderSolverOptions(resolution=13, top_k=32, iterations=300, basins=0))
    print(f"{A2.shape[0]} instances: heavy reference run took {time.time() - t0:.0f} s")
    ref = np.load(os.path.join(ROOT, "tests", "data", "leader_reference.npz"))
    A3, B3 = torch.from_numpy(ref["A"]).double(), torch.from_numpy(ref["B"]).double()
    calls, rows = [], []
    real_trials, real_refine = game._trial_points, game.refine_candidates

    def counting(*a):
        calls.append(1)
        return real_trials(*a)

    def counting_rows(A, B, u, *a, **kw):
        rows.append(u.shape[0])
        return real_refine(A, B, u, *a, **kw)

    game._trial_points, game.refine_candidates = counting, counting_rows
    print("| setting | short of the reference by > 1e-4 (of 3,200) | worst | candidates per instance "
          "| short of SLSQP by > 1e-4 (of 140) | worst | short of the heavy run by > 1e-9 (of 1,780) "
          "| worst | iterations (one DP stage) | ms per DP stage (90 states) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    results = {}
    for name, kw in SETTINGS.items():
        o = LeaderSolverOptions(**kw)
        rows.clear()
        d3 = solve_leader(A3, B3, 10.0, o)[0].numpy() - ref["reference"]
        cands = sum(rows) / A3.shape[0]
        d1 = solve_leader(A1, B1, 10.0, o)[0].numpy() - ref1
        d2 = (solve_leader(A2, B2, 10.0, o)[0] - ref2).numpy()
        calls.clear()
        solve_leader(A90, B90, 10.0, o)
        results[name] = (o, d3, cands, d1, d2, len(calls))
    game._trial_points, game.refine_candidates = real_trials, real_refine
    # the settings timed in turn, round after round (this machine's speed drifts within minutes)
    times = {name: [] for name in SETTINGS}
    for _ in range(15):
        for name, (o, *_) in results.items():
            t0 = time.perf_counter()
            solve_leader(A90, B90, 10.0, o)
            times[name].append(time.perf_counter() - t0)
    for name, (o, d3, cands, d1, d2, its) in results.items():
        ms = 1000 * sorted(times[name])[len(times[name]) // 2]
        print(f"| {name} | {(d3 < -1e-4).sum()} | {min(d3.min(), 0):.1e} | {cands:.2f} "
              f"| {(d1 < -1e-4).sum()} | {min(d1.min(), 0):.1e} | {(d2 < -1e-9).sum()} | {min(d2.min(), 0):.1e} "
              f"| {its} | {ms:.1f} |", flush=True)


if __name__ == "__main__":
    main()
