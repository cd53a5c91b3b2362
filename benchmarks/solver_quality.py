#!/usr/bin/env python3
"""Quality and speed of the leader-subproblem solver against 150-start SLSQP (docs/solver.md).

    python benchmarks/solver_quality.py            # needs scipy

Instances: 60 random (A, B ~ 3 N(0,1)) and 80 from the paper's DP (composites of all five types
at t = 0 and t = 3). For each solver setting: how many instances fall short of the best of 150
SLSQP starts by more than 1e-4, the worst gap, and ms per batch of 90 instances.
"""
import itertools
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def instances():
    import torchstack
    from torchstack.game import composite, fse_dp
    t = torchstack.build_tables()
    c = t.config
    g = torch.Generator().manual_seed(1)
    out = [(3 * torch.randn(6, 6, generator=g), 3 * torch.randn(6, 6, generator=g)) for _ in range(60)]
    r = fse_dp(t.next_state, t.leader_reward, t.driver_reward, t.terminal_reward, c.sigma, c.lam, c.gamma)
    for k in range(5):
        for tt in (0, 3):
            A = composite(t.leader_reward, r.leader_value[k, tt + 1], t.next_state, c.gamma)
            B = composite(t.driver_reward[k], r.driver_value[k, tt + 1], t.next_state, c.gamma)
            for s in torch.randperm(90, generator=g)[:8]:
                out.append((A[s], B[s]))
    return out


def main():
    torch.set_default_dtype(torch.float64)
    from slsqp_reference import slsqp_best

    from torchstack.game import LeaderSolverOptions, solve_leader
    inst = instances()
    A = torch.stack([a for a, _ in inst])
    B = torch.stack([b for _, b in inst])
    t0 = time.time()
    ref = np.array([slsqp_best(A[i].numpy(), B[i].numpy(), 10.0, 150, seed=i) for i in range(len(inst))])
    print(f"{len(inst)} instances; 150-start SLSQP took {time.time() - t0:.0f} s "
          f"({(time.time() - t0) / len(inst) * 1000:.0f} ms per instance)")
    g = torch.Generator().manual_seed(2)
    A90, B90 = 3 * torch.randn(90, 6, 6, generator=g), 3 * torch.randn(90, 6, 6, generator=g)
    print("| grid resolution | top_k | iterations | steps | short of SLSQP | worst gap | better than SLSQP | ms / 90 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    default = LeaderSolverOptions()
    for res, k, it, steps in itertools.product([None, 6], [4, 8, 16], [10, 30], [(1e-3, 1e-2, 0.1, 1.0), default.steps]):
        o = LeaderSolverOptions(resolution=res, top_k=k, iterations=it, steps=steps)
        v, _ = solve_leader(A, B, 10.0, o)
        d = v.numpy() - ref
        solve_leader(A90, B90, 10.0, o)
        t0 = time.perf_counter()
        for _ in range(5):
            solve_leader(A90, B90, 10.0, o)
        ms = (time.perf_counter() - t0) / 5 * 1000
        mark = " (default)" if o == default else ""
        print(f"| {res or 10}{mark} | {k} | {it} | {len(steps)} | {(d < -1e-4).sum()} | {min(d.min(), 0):.2e} | "
              f"{(d > 1e-4).sum()} | {ms:.1f} |")


if __name__ == "__main__":
    main()
