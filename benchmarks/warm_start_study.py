#!/usr/bin/env python3
"""Would warm-starting the leader subproblem from the previous meta iteration keep the results?

    python benchmarks/warm_start_study.py --iters 300      # about 1 minute on 2 cores

The meta utility moves little per iteration, so last iteration's strategy at each (t, x) is a
good start. The study trains with the package's solver (cold: grid + refinement, every
iteration) and, at every solve, also runs a warm-started variant: refine last iteration's
warm strategy under the new composites, check it against a coarse grid (1/4) and fall back to
the cold solver where a grid point beats it. It prints how often and by how much the warm
value falls short of the cold one, and the time of each (docs/performance.md).
"""
import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import torch  # noqa: E402


def warm_solve(A, B, lam, start, options, cold, check_resolution=4):
    """Refine ``start [n, mL]`` on the instances ``A, B [n, mL, mF]``; cold solve where a point
    of the coarse grid is better than the refined start. Returns (value [n], strategy [n, mL])."""
    import torchstack.game.grid as grids
    import torchstack.game.solver as game
    mL = A.shape[1]
    fu = game.objective_columns(A, B, start.unsqueeze(-1), lam).squeeze(-1)
    u, fu = game.refine_candidates(A, B, start, fu, lam, options)
    grid = grids._grid_points(mL, check_resolution).to(A.dtype)
    beaten = grids._grid_values(A, B, grid, lam).amax(-1) > fu + options.tolerance * fu.abs().clamp(min=1.0)
    if beaten.any():
        fu[beaten], u[beaten] = cold(A[beaten], B[beaten], lam, options)
    return fu, u, int(beaten.sum())


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iters", type=int, default=300)
    args = p.parse_args()
    torch.set_default_dtype(torch.float64)
    import torchstack.game.fse as game
    import torchstack.learn.meta as meta
    from torchstack.config import load_config
    from torchstack.game.scenario import build_tables
    from torchstack.learn.data import TreeIndex
    from torchstack.training import fresh_state, load_or_generate_data, sample_batch, training_pool

    config = load_config(None, ["train.model=tabular"])  # Alg. 1 on the tabular utility (meta.meta_iteration)
    tables = build_tables(config.scenario)
    records, _, _ = load_or_generate_data(config, tables)
    state = fresh_state(config, tables)
    pool = TreeIndex.build(training_pool(config, records))
    cold = game.solve_leader
    last = {}
    acc = {"solves": 0, "short": 0, "worst": 0.0, "fallback": 0, "cold_s": 0.0, "warm_s": 0.0, "instances": 0}
    stage = [0]

    def both(A, B, lam, options=game.LeaderSolverOptions()):
        key = stage[0]
        stage[0] += 1
        t0 = time.perf_counter()
        v, u = cold(A, B, lam, options)
        t1 = time.perf_counter()
        if key in last:
            vw, uw, fb = warm_solve(A, B, lam, last[key], options, cold)
            acc["warm_s"] += time.perf_counter() - t1
            acc["cold_s"] += t1 - t0
            gap = v - vw
            acc["solves"] += 1
            acc["instances"] += gap.numel()
            acc["short"] += int((gap > 1e-9).sum())
            acc["worst"] = max(acc["worst"], float(gap.max()))
            acc["fallback"] += fb
            last[key] = uw  # the warm chain follows itself
        else:
            last[key] = u
        return v, u  # training itself follows the cold solver

    game.follower_stage.__globals__["solve_leader"] = both  # the DP's stage solves (game.fse)
    try:
        g = state.params
        for it in range(args.iters):
            stage[0] = 0
            _, tr, te = sample_batch(config, pool, state.generator)
            g, _ = meta.meta_iteration(tables, g, tr, te, config.train.alpha, config.train.beta)
            if (it + 1) % 100 == 0 or it + 1 == args.iters:
                n = max(acc["solves"], 1)
                print(f"iteration {it + 1}: warm short of cold by > 1e-9 on {acc['short']} of {acc['instances']} "
                      f"instance solves (worst {acc['worst']:.3g}); coarse-grid fallbacks {acc['fallback']}; "
                      f"ms per stage solve: cold {1000 * acc['cold_s'] / n:.1f}, warm {1000 * acc['warm_s'] / n:.1f}",
                      flush=True)
    finally:
        game.follower_stage.__globals__["solve_leader"] = cold


if __name__ == "__main__":
    main()
