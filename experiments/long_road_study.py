#!/usr/bin/env python3
"""Roads longer than the horizon (SPEC 14, issue 26): what the oracle does on roads of P positions.

The paper's road (3 lanes, 3 speeds, the paper's five types, horizon 5, sigma [1,0,0,1,0]) lengthened
to P positions, with three obstacles in every block of 10 positions drawn by a seed (never two in
one position, none on the last three positions of the goal's lane), the goal at [P - 1, 0, 0]. For
each road length, layout seed, cost rule (``crash_cost``), value beyond the horizon
(``plan.terminal_value``) and type, the oracle (her true utility as the planner's model, Alg. 4)
drives from ``--starts`` seeded random states with the step limit that follows the road
(``plan.max_steps = 0``), or ``--max-steps``. Printed per setting: the share of drives that reach
the goal, crash (end in an obstacle cell) and stall (neither), and the mean steps of the successful
drives, per type (the worst type first) and over all types; for the paper's types and for the same
types with a distance term that does not grow with the road (``--drivers scaled``, SPEC 14).

    python experiments/long_road_study.py --lengths 10,20,40,60,100 --seeds 5 --starts 100 --out
    experiments/out/long_road
    python experiments/long_road_study.py --report experiments/out/long_road     # the tables again
"""
import argparse
import itertools
import json
import os
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

RULES = ("paper", "distance")
TERMINALS = ("none", "team", "steps")


def long_road(P: int, seed: int, drivers: str = "paper", base=None):
    """The paper's scenario lengthened to P positions with a seeded obstacle layout (P = 10, seed
    None: the paper's own road). ``drivers``: the paper's types, or ``scaled``: the same with c11
    scaled by 9 / (P - 1) (SPEC 14: a distance term that does not grow with the road, so weak far
    from the goal)."""
    import dataclasses

    import torch

    from torchstack.config import ScenarioConfig
    base = base or ScenarioConfig()
    if drivers == "scaled":
        f = 9 / (P - 1)
        base = dataclasses.replace(base, driver_types=tuple(
            dataclasses.replace(d, name=d.name + " (c11 scaled)", c1=(d.c1[0] * f,
                                                                      d.c1[1])) for d in base.driver_types))
    if seed is None:
        return dataclasses.replace(base, positions=P, goal=(P - 1, 0, 0))
    gen = torch.Generator().manual_seed(seed)
    obstacles = set()
    for block in range(0, P, 10):
        used = set()
        for _ in range(3):
            for _ in range(20):  # a free position of the block, one obstacle a position
                p = block + 1 + int(torch.randint(0, 9, (1,), generator=gen))
                y = int(torch.randint(0, base.lanes, (1,), generator=gen))
                if p < P and p not in used and not (y == 0 and p >= P - 3):
                    used.add(p)
                    obstacles.add((p, y))
                    break
    return dataclasses.replace(base, positions=P, goal=(P - 1, 0, 0), obstacles=tuple(sorted(obstacles)))


def drives(scenario, rule: str, terminal: str, starts: int, seed: int, max_steps: int):
    """Per type (0-based): the oracle's drives from ``starts`` seeded free states: a list of
    (reached, crashed, steps)."""
    import dataclasses

    import torch

    from torchstack.config import PlanConfig, step_limit
    from torchstack.drive.planning.drives import run_episode
    from torchstack.drive.planning.plans import make_plan
    from torchstack.game.scenario import build_tables
    sc = dataclasses.replace(scenario, crash_cost=rule)
    tables = build_tables(sc)
    free = (~tables.obstacle_mask()).nonzero().squeeze(-1)
    free = free[~tables.goal_mask[free]]
    gen = torch.Generator().manual_seed(10_000 + seed)
    chosen = free[torch.randperm(free.numel(), generator=gen)[:starts]].tolist()
    limit = max_steps or step_limit(PlanConfig(), sc)
    out = {}
    for k in range(sc.num_types):
        plan = make_plan(tables, tables.driver_reward[k], k, terminal=terminal)
        rows = []
        for s in chosen:
            ep = run_episode(tables, plan, k, s, limit)
            rows.append((ep.reached, ep.crashed, ep.steps))
        out[k] = rows
    return out


def summary(rows):
    n = len(rows)
    reached = sum(r for r, _, _ in rows)
    crashed = sum(c for _, c, _ in rows)
    steps = [s for r, _, s in rows if r]
    return {"n": n, "reached": reached / n, "crashed": crashed / n, "stalled": (n - reached - crashed) / n,
            "steps": sum(steps) / len(steps) if steps else float("nan")}


def report(results):
    print("| drivers | P | crash_cost | terminal_value | reached (worst type) | reached (all) | crashed | stalled | steps |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    keys = sorted({(r["drivers"], r["P"], r["rule"], r["terminal"]) for r in results})
    for dr, P, rule, term in keys:
        rows = [r for r in results if (r["drivers"], r["P"], r["rule"], r["terminal"]) == (dr, P, rule, term)]
        by_type = {}
        for r in rows:
            by_type.setdefault(r["type"], []).extend(map(tuple, r["drives"]))
        every = [d for ds in by_type.values() for d in ds]
        worst = min(by_type, key=lambda k: summary(by_type[k])["reached"])
        s, w = summary(every), summary(by_type[worst])
        print(f"| {dr} | {P} | {rule} | {term} | {100 * w['reached']:.1f} % (type {worst + 1}) | {100 * s['reached']:.1f} % | "
              f"{100 * s['crashed']:.1f} % | {100 * s['stalled']:.1f} % | {s['steps']:.1f} |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--lengths", default="10,20,40,60,100")
    p.add_argument("--seeds", type=int, default=5, help="obstacle layouts per length (the paper's own road at P = 10)")
    p.add_argument("--starts", type=int, default=100, help="seeded random start states per layout and type")
    p.add_argument("--rules", default=",".join(RULES))
    p.add_argument("--terminals", default=",".join(TERMINALS))
    p.add_argument("--drivers", default="paper,scaled", help="driver sets: paper, scaled (c11 x 9 / (P - 1))")
    p.add_argument("--max-steps", type=int, default=0, help="step limit (0: plan.max_steps' default, from the road)")
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "out", "long_road"))
    p.add_argument("--report", metavar="DIR", help="print the tables of a finished run and stop")
    args = p.parse_args(argv)
    import torch
    torch.set_default_dtype(torch.float64)
    if args.report:
        with open(os.path.join(args.report, "results.json")) as f:
            report(json.load(f))
        return
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "results.json")
    results = json.load(open(path)) if os.path.exists(path) else []
    done = {(r["P"], r["seed"], r["rule"], r["terminal"], r["drivers"]) for r in results}
    from tqdm import tqdm
    todo = [(P, s, rule, term, dr) for P in map(int, args.lengths.split(",")) for s in range(args.seeds)
            for rule, term, dr in itertools.product(args.rules.split(","), args.terminals.split(","),
                                                    args.drivers.split(","))
            if (P, s, rule, term, dr) not in done and not (P == 10 and s > 0)]
    for P, s, rule, term, dr in tqdm(todo, desc="long roads"):
        scenario = long_road(P, None if P == 10 else s, dr)
        for k, rows in drives(scenario, rule, term, args.starts, s, args.max_steps).items():
            results.append({"P": P, "seed": s, "rule": rule, "terminal": term, "drivers": dr, "type": k,
                            "drives": rows, "obstacles": [list(o) for o in scenario.obstacles]})
        with open(path + ".tmp", "w") as f:
            json.dump(results, f)
        os.replace(path + ".tmp", path)
    report(results)


if __name__ == "__main__":
    main()
