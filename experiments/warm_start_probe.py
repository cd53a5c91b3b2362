#!/usr/bin/env python3
"""How far a warm start could take the leader solve of the online step (issue 30, item 3): a probe.

An online assistant (SPEC 12) plans again whenever her model moves; consecutive plans solve the leader
subproblem at the same (stage, state) rows under slightly different composites. This drives an online
assistant as ``benchmarks/bench.py``'s ``online_step_ms`` does (the default residual model from type 1's
coefficients, type 2's drives), records every leader solve (the package's solver, unchanged), and for each
solve after the first of its rows refines from the previous solve's strategies alone (the solver's own
refinement, :func:`~torchstack.game.solver.refine_candidates`, one start per row instead of the grid's
candidates). It prints how often that warm answer reaches the cold solve's value (within 1e-9, relative),
how far short it falls elsewhere, and the time of each; and the same guarded by the solver's grid screen (a
row whose best grid point beats its warm answer is solved cold). Nothing in the package changes.

    python experiments/warm_start_probe.py --drives 6
"""
import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--drives", type=int, default=6, help="online drives of type 2 (default 6)")
    args = p.parse_args(argv)
    from torchstack.config import AdaptConfig, OnlineConfig, PlanConfig
    from torchstack.drive.online.assistant import OnlineAssistant
    from torchstack.game import solver as S
    from torchstack.game.grid import grid_screen
    from torchstack.game.scenario import build_tables, state_index
    from torchstack.learn.features import true_coefficients
    from torchstack.learn.models import driver_model
    calls, cold = [], S._solve

    def recording(A, B, lam, options):
        t0 = time.perf_counter()
        value, strategy = cold(A, B, lam, options)
        calls.append((A.clone(), B.clone(), lam, options, value.clone(), strategy.clone(), time.perf_counter() - t0))
        return value, strategy
    S._solve = recording
    stages = sum(1 for s in build_tables().config.sigma if s)  # a plan solves its decision stages in turn
    tables = build_tables()
    model = driver_model("residual", tables)
    a = OnlineAssistant(tables, model, (true_coefficients(tables)[0], torch.zeros_like(tables.leader_reward)),
                        OnlineConfig(), AdaptConfig(), PlanConfig())
    gen = torch.Generator().manual_seed(0)
    start = state_index(tables.config, (0, 1, 0))
    for _ in range(args.drives):
        a.drive(1, start, gen)
    S._solve = cold
    reached, short, t_cold, t_warm, pairs, n = 0, [], 0.0, 0.0, 0, 0
    t_grid, cold_rows, g_reached, g_short = 0.0, 0, 0, []
    with torch.inference_mode():
        for i in range(stages, len(calls)):
            A2, B2, lam, options, value, strategy, seconds = calls[i]
            prev = calls[i - stages][5]  # the same stage of the plan before: the same rows
            if prev.shape != strategy.shape:
                continue
            A2, B2 = A2.reshape(-1, *A2.shape[-2:]), B2.reshape(-1, *B2.shape[-2:])
            value, prev = value.reshape(-1), prev.reshape(-1, prev.shape[-1])
            n += value.shape[0]
            t0 = time.perf_counter()
            f0 = S.objective_columns(A2, B2, prev.unsqueeze(-1), lam).squeeze(-1)
            _, fw = S.refine_candidates(A2, B2, prev, f0, lam, options)
            t_warm += time.perf_counter() - t0
            t_cold += seconds
            pairs += 1
            ok = fw >= value - 1e-9 * value.abs().clamp(min=1.0)
            reached += int(ok.sum())
            short += (value - fw)[~ok].tolist()
            t0 = time.perf_counter()  # the guard: the grid screen; a row whose best grid point beats its warm answer
            _, f_grid, _, _ = grid_screen(A2, B2, lam, options)  # the solver's step 1: every grid point's value
            flagged = f_grid.amax(-1) > fw + 1e-9 * fw.abs().clamp(min=1.0)
            t_grid += time.perf_counter() - t0
            cold_rows += int(flagged.sum())
            guarded = torch.where(flagged, value, fw)  # flagged rows solved cold
            g_ok = guarded >= value - 1e-9 * value.abs().clamp(min=1.0)
            g_reached += int(g_ok.sum())
            g_short += (value - guarded)[~g_ok].tolist()
    print(f"{len(calls)} leader solves recorded ({stages} per plan), {pairs} after a solve of the same stage's rows "
          f"({n} rows)")
    print(f"warm answer reaches the cold one on {reached} of {n} rows ({100 * reached / max(n, 1):.2f} %); "
          f"short elsewhere by median {sorted(short)[len(short) // 2] if short else 0:.3g}, max {max(short) if short else 0:.3g}")
    print(f"time: cold {1000 * t_cold / max(pairs, 1):.1f} ms per solve, warm refinement {1000 * t_warm / max(pairs, 1):.1f} ms")
    print(f"guarded by the grid screen ({1000 * t_grid / max(pairs, 1):.1f} ms per solve): {cold_rows} of {n} rows solved cold "
          f"({100 * cold_rows / max(n, 1):.2f} %); reaches the cold value on {g_reached} of {n} rows"
          + (f", short elsewhere by at most {max(g_short):.3g}" if g_short else ""))


if __name__ == "__main__":
    main()
