#!/usr/bin/env python3
"""Is another leader solver bit for bit the package's? (issue 20; docs/solver.md, "Second round")

    python benchmarks/solver_bits.py                                  # against benchmarks/solver_before.py
    git show 4d366d9:torchstack/game/solver.py > /tmp/old_solver.py        # or the solver of any commit
    python benchmarks/solver_bits.py --against /tmp/old_solver.py --set grid_dtype=float32

Both solvers get the same instances: the 3,200 of ``tests/data/leader_reference.npz`` (lam = 10),
the 600 of ``tests/data/leader_reference_lambdas.npz`` (lam = 1, 30, 100, 1000), the five stages of
the first five second-order meta iterations of ``configs/paper.toml`` (450) and every decision
stage of the planner of each true type of the paper's and the four-lane scenario (2,052). It prints,
per set, how many answers (value and strategy) are equal to the bit, the largest differences, and
the instances short of the reference sets' maxima by more than 1e-4; then the CPU time of both on
the DP stages, in turn. The DP stages are where results come from: the tabular meta-learning
amplifies a difference of 1e-9 in a strategy to about 5e-3 in 1,500 iterations (docs/solver.md), so
a solver that is not bit for bit moves docs/results.md. About a minute on 2 cores.
"""
import argparse
import dataclasses
import importlib.util
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402
import torch  # noqa: E402


def load_solver(path: str):
    """The module at ``path``; it must define ``solve_leader(A, B, lam)``."""
    spec = importlib.util.spec_from_file_location("other_solver", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["other_solver"] = module
    spec.loader.exec_module(module)
    return module


def dp_stages():
    """``[(name, A, B, lam)]``: the leader subproblems of meta iterations and of the planner's DP."""
    import torchstack.game.fse as game
    from torchstack.config import load_config
    from torchstack.drive.planning.plans import make_plan
    from torchstack.game.scenario import build_tables
    from torchstack.learn.data import generate_dataset
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    from bench import meta_stepper
    seen, solve = [], game.solve_leader

    def record(A, B, lam, *args, **kwargs):
        seen.append((A.detach().reshape(-1, *A.shape[-2:]).clone(), B.detach().reshape(-1, *B.shape[-2:]).clone(), lam))
        return solve(A, B, lam, *args, **kwargs)

    game.solve_leader = record
    try:
        config = load_config(os.path.join(ROOT, "configs", "paper.toml"))
        tables = build_tables(config.scenario)
        records = generate_dataset(tables, config.train.trees_per_type, config.scenario.seed)
        step = meta_stepper(config, tables, records, "cpu")
        for _ in range(5):
            step()
        stages = [(f"meta iteration {i + 1}", *s) for i, s in enumerate(seen)]
        for name in ("paper.toml", "four_lanes.toml"):
            config = load_config(os.path.join(ROOT, "configs", name))
            tables = build_tables(config.scenario)
            for k in range(config.scenario.num_types):
                seen.clear()
                make_plan(tables, tables.driver_reward[k], k)
                stages += [(f"{name} planner, type {k + 1}", *s) for s in seen]
    finally:
        game.solve_leader = solve
    return stages


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--against", default=os.path.join(ROOT, "benchmarks", "solver_before.py"),
                   help="a module file with solve_leader(A, B, lam) (default: benchmarks/solver_before.py)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a LeaderSolverOptions field for the package's solver, e.g. grid_dtype=float32, tolerance=1e-9")
    args = p.parse_args()
    from torchstack.game.solver import LeaderSolverOptions, solve_leader
    changes = {}
    for item in args.set:
        key, _, text = item.partition("=")
        if key not in {f.name for f in dataclasses.fields(LeaderSolverOptions)}:
            p.error(f"--set {item}: {key!r} is not a LeaderSolverOptions field")
        if key == "grid_dtype":
            changes[key] = None if text == "None" else getattr(torch, text)
        else:  # a number (JSON: 1e-9, 12, Infinity)
            changes[key] = json.loads(text)
    options = LeaderSolverOptions(**changes)
    other = load_solver(args.against)
    torch.set_default_dtype(torch.float64)

    ref = np.load(os.path.join(ROOT, "tests", "data", "leader_reference.npz"))
    refl = np.load(os.path.join(ROOT, "tests", "data", "leader_reference_lambdas.npz"))
    sets = [("reference set, lam 10", torch.from_numpy(ref["A"]), torch.from_numpy(ref["B"]), float(ref["lam"]),
             ref["reference"])]
    for lam in (1.0, 30.0, 100.0, 1000.0):
        m = refl["lam"] == lam
        sets.append((f"reference set, lam {lam:g}", torch.from_numpy(refl["A"][m]), torch.from_numpy(refl["B"][m]),
                     lam, refl["reference"][m]))
    stages = dp_stages()
    print(f"{'instances':40s} {'equal':>13s} {'max |dv|':>9s} {'max |du|':>9s} {'short':>6s}")
    for name, A, B, lam, best in sets:
        report(name, [(A, B, lam)], solve_leader, other.solve_leader, options, best)
    report(f"DP stages ({len(stages)})", [(A, B, lam) for _, A, B, lam in stages], solve_leader, other.solve_leader,
           options, None)
    mine, theirs = float("inf"), float("inf")
    for _ in range(3):  # CPU time on the DP stages, the two in turn
        t = time.process_time()
        for _, A, B, lam in stages:
            solve_leader(A, B, lam, options)
        mine = min(mine, time.process_time() - t)
        t = time.process_time()
        for _, A, B, lam in stages:
            other.solve_leader(A, B, lam)
        theirs = min(theirs, time.process_time() - t)
    n = len(stages)
    print(f"CPU per DP stage: package {1e3 * mine / n:.2f} ms, {os.path.basename(args.against)} {1e3 * theirs / n:.2f} ms "
          f"(x{theirs / mine:.2f}; this process, minimum of 3 rounds)")


def report(name, batches, mine, theirs, options, best):
    equal = total = short = 0
    dv = du = 0.0
    for A, B, lam in batches:
        v, u = mine(A, B, lam, options)
        v0, u0 = theirs(A, B, lam)
        equal += int(((v == v0) & (u == u0).all(-1)).sum())
        total += v.numel()
        dv, du = max(dv, float((v - v0).abs().max())), max(du, float((u - u0).abs().max()))
        if best is not None:
            short += int((v.numpy() < best - 1e-4).sum())
    print(f"{name:40s} {equal:>6d}/{total:<6d} {dv:9.1e} {du:9.1e} {short if best is not None else '-':>6}")


if __name__ == "__main__":
    main()
