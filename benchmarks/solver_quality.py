#!/usr/bin/env python3
"""Quality and speed of the leader-subproblem solver settings (docs/solver.md).

    python benchmarks/solver_quality.py            # needs scipy; about 5 minutes on 2 cores

Two yardsticks:
* 140 instances against the best of 150 random-start SLSQP solves (the paper's method, SPEC 4's
  bar): 60 random (A, B ~ 3 N(0,1)) and 80 from the paper's DP (all five types, t = 0 and 3).
* 1,780 instances against a much heavier run of the same solver (grid 1/13, top 32, 300
  iterations): every state of the DP of the five true types and of the initial meta utility at
  t = 0 and 3 (1,080), 500 random at scale 3 and 200 at scale 10 (sharper than any DP instance).
For each setting: instances short by more than 1e-4 (SLSQP) or 1e-9 (heavy run), the worst gap,
refinement iterations, and ms per batch of the 90 states of one DP stage.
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
    "default": {},
    "gradient steps only (the first solver, 60 iterations)": dict(face_fractions=(), newton_shifts=()),
    "no Newton steps": dict(newton_shifts=()),
    "no face steps": dict(face_fractions=()),
    "Newton without shifts": dict(newton_shifts=(0.0,)),
    "at most 12 iterations": dict(iterations=12),
    "top 6": dict(top_k=6),
    "top 4": dict(top_k=4),
    "grid 1/8": dict(resolution=8),
    "grid 1/8, top 12": dict(resolution=8, top_k=12),
    "grid 1/6, top 16": dict(resolution=6, top_k=16),
}


def dp_stage_instances(tables, utilities):
    """Every state's (A, B) at t = 0 and t = 3 of the DP with each driver utility: [n, 90, 6, 6]."""
    from torchstack.game import composite, fse_dp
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
    from torchstack.meta import initial_meta_utility
    g0 = initial_meta_utility(tables, TrainConfig().init_noise, torch.Generator().manual_seed(tables.config.seed))
    As, Bs = dp_stage_instances(tables, torch.cat([tables.driver_reward, g0[None]]))
    g = torch.Generator().manual_seed(5)
    parts_A = [As.reshape(-1, 6, 6), 3 * torch.randn(500, 6, 6, generator=g)]
    parts_B = [Bs.reshape(-1, 6, 6), 3 * torch.randn(500, 6, 6, generator=g)]
    parts_A.append(10 * torch.randn(200, 6, 6, generator=g))
    parts_B.append(10 * torch.randn(200, 6, 6, generator=g))
    return torch.cat(parts_A), torch.cat(parts_B), As[0], Bs[0]


def timed_ms(fn, repeat=7):
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * sorted(times)[len(times) // 2]


def main():
    torch.set_default_dtype(torch.float64)
    from slsqp_reference import slsqp_best

    import torchstack
    import torchstack.game as game
    from torchstack.game import LeaderSolverOptions, solve_leader
    tables = torchstack.build_tables()
    A1, B1 = slsqp_instances(tables)
    t0 = time.time()
    ref1 = np.array([slsqp_best(A1[i].numpy(), B1[i].numpy(), 10.0, 150, seed=i) for i in range(A1.shape[0])])
    print(f"{A1.shape[0]} instances: 150-start SLSQP took {(time.time() - t0) / A1.shape[0] * 1000:.0f} ms per instance")
    A2, B2, A90, B90 = corpus(tables)
    t0 = time.time()
    ref2, _ = solve_leader(A2, B2, 10.0, LeaderSolverOptions(resolution=13, top_k=32, iterations=300))
    print(f"{A2.shape[0]} instances: heavy reference run took {time.time() - t0:.0f} s")
    calls = []
    real = game._trial_points

    def counting(*a):
        calls.append(1)
        return real(*a)

    game._trial_points = counting
    print("| setting | short of SLSQP by > 1e-4 (of 140) | worst | short of the heavy run by > 1e-9 (of 1,780) "
          "| worst | iterations (one DP stage) | ms per DP stage (90 states) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, kw in SETTINGS.items():
        o = LeaderSolverOptions(**kw)
        d1 = solve_leader(A1, B1, 10.0, o)[0].numpy() - ref1
        d2 = (solve_leader(A2, B2, 10.0, o)[0] - ref2).numpy()
        calls.clear()
        solve_leader(A90, B90, 10.0, o)
        its = len(calls)
        ms = timed_ms(lambda: solve_leader(A90, B90, 10.0, o))
        print(f"| {name} | {(d1 < -1e-4).sum()} | {min(d1.min(), 0):.1e} | {(d2 < -1e-9).sum()} | {min(d2.min(), 0):.1e} "
              f"| {its} | {ms:.1f} |", flush=True)
    game._trial_points = real


if __name__ == "__main__":
    main()
