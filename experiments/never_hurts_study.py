#!/usr/bin/env python3
"""Adaptation that never hurts (issue 29, item 4): the meta model, the adapted model and choices between them,
per driver, over driver sets and seeds, from every start state.

For each driver set (a scenario file) and seed s it trains the default model as the package's own command does
(:func:`torchstack.runs.train_checkpoint`; or reuses the checkpoint),
``python train.py [--config CONFIG] --seed 768432+s --ckpt OUT/SET/sS.pt``, then for
every driver type adapts the meta model to her trees (Alg. 3, the package's defaults, one generator seeded with
the scenario's seed, types in turn as ``evaluate.py`` does), plans with the meta, the adapted and her true
utility (the oracle), and drives every start state (``evaluate.py --starts all``'s: off the obstacles and the
goal) with her true answers: her regret against the oracle and whether she reached the goal, per start.

The choices, each made per driver from what the planner has (her trees, the two models), never from her true
utility:

* ``adapted``: always the adapted model (today's ``evaluate.py``); ``meta``: never adapt;
* ``guarded`` (``adapt.plan_choice = "guarded"``, :mod:`torchstack.drive.planning.choice`): of the plans of the models
  kappa = 0, 1/4, 1/2, 3/4, 1 of the way from meta to adapted, the one the adapted model expects most of in the
  drives from every start (her answers as it says, its utility);
* ``guarded-2``: the same between the meta and the adapted plan only (``adapt.plan_candidates = 2``);
* ``held-out``: the model with the lower cross-entropy on her held-out trees (the last ``adapt.held_out_trees``).

Each record also keeps what the meta model expects of the meta and the adapted plan (``values``: plan x model).

    python experiments/never_hurts_study.py --seeds 5 --out experiments/out/never_hurts
    python experiments/never_hurts_study.py --seeds 5 --out experiments/out/never_hurts --report-only

Results per (set, seed) go to ``OUT/SET/sS.json``; a finished one is not run again.
"""
import argparse
import json
import math
import os
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
SETS = {"paper": None, "out_of_family": "configs/out_of_family.toml", "four_lanes": "configs/four_lanes.toml",
        "four_lanes_out_of_family": "configs/four_lanes_out_of_family.toml", "attention": "configs/attention.toml"}
CHOICES = ("adapted", "meta", "guarded", "held-out")


def train(args, name, s):
    ck = os.path.join(args.out, name, f"s{s}.pt")
    if not os.path.exists(ck):
        import torch

        from torchstack.runs import run_config, train_checkpoint
        torch.set_default_dtype(torch.float64)
        cfg = os.path.join(ROOT, SETS[name]) if SETS[name] else None
        part = ck + ".partial.pt"
        status = train_checkpoint(run_config(cfg, seed=768432 + s), part, logdir=os.path.join(args.out, name, "runs"),
                                  data_dir=os.path.join(args.out, name, f"data{s}"))
        if status:
            raise SystemExit(f"never_hurts_study: training {part} failed (exit status {status})")
        os.replace(part, ck)
    return ck


def study(args, name, s) -> dict:
    import torch

    from torchstack.cli import load_meta_checkpoint
    from torchstack.drive.planning.choice import closed_loop, path_point, value_matrix
    from torchstack.drive.planning.plans import make_plan
    from torchstack.drive.planning.starts import start_states
    from torchstack.game.scenario import build_tables
    from torchstack.game.solver import LeaderSolverOptions
    from torchstack.learn.adaptation import adapt_parameters
    from torchstack.learn.meta import predictive_loss
    from torchstack.learn.models import model_of, params_to
    from torchstack.training import held_out, load_or_generate_data, training_pool
    torch.set_default_dtype(torch.float64)
    ck, config = load_meta_checkpoint(train(args, name, s), None, [])
    sc = config.scenario
    tables = build_tables(sc)
    records, _, _ = load_or_generate_data(config, tables, os.path.join(args.out, name, f"data{s}"))
    pool, kept = training_pool(config, records), held_out(config, records)
    model = model_of(config, tables)
    p_meta = params_to(ck["params"], "cpu")
    solver = LeaderSolverOptions.from_config(config.solver)
    starts = torch.tensor(start_states(tables))
    gen = torch.Generator().manual_seed(sc.seed)
    steps = config.step_limit
    plan = lambda g, k, sigma: make_plan(tables, g, k, solver, terminal=config.plan.terminal_value,  # noqa: E731
                                         terminal_stages=config.plan.terminal_stages, sigma=sigma)
    from tqdm import tqdm
    out = {"set": name, "seed": s, "drivers": []}
    for k in range(sc.num_types):
        p_adapted = adapt_parameters(model, p_meta, pool.of_type(k), config.adapt, gen, solver)
        g = {"meta": model.utility(p_meta), "adapted": model.utility(p_adapted)}
        sig = {"meta": model.sigma(p_meta), "adapted": model.sigma(p_adapted)}
        plans = {m: plan(g[m], k, sig[m]) for m in ("meta", "adapted")}
        plans["oracle"] = plan(tables.driver_reward[k], k, sc.driver_sigma(k))
        truth = {m: closed_loop(tables, p.leader_policy, p.driver_response, tables.driver_reward[k], steps)
                 for m, p in plans.items()}
        V, R = value_matrix(tables, [plans["meta"].leader_policy, plans["adapted"].leader_policy],
                         [(g["meta"], sig["meta"]), (g["adapted"], sig["adapted"])], starts, steps)
        rows = kept.of_type(k)
        ce = {m: float(predictive_loss(tables, g[m], rows, solver, sigma=sig[m])) for m in ("meta", "adapted")}
        d = {"type": k + 1, "values": V.tolist(), "reached": R.tolist(), "cross_entropy": ce}
        for m in ("meta", "adapted"):
            regret = truth["oracle"][0][starts] - truth[m][0][starts]
            d[m] = {"regret": float(regret.mean()), "success": float(truth[m][1][starts].double().mean())}
        for kappa in args.kappas:  # plans of the models between meta and adapted, v = v_meta + kappa (v_adapted - v_meta)
            p_k = path_point(p_meta, p_adapted, kappa)
            pk = plan(model.utility(p_k), k, model.sigma(p_k))
            Vk, Rk = value_matrix(tables, [pk.leader_policy], [(g["meta"], sig["meta"]), (g["adapted"],
                                                                                          sig["adapted"])],
                                  starts, steps)
            v, r = closed_loop(tables, pk.leader_policy, pk.driver_response, tables.driver_reward[k], steps)
            d[f"kappa{kappa:g}"] = {"values": Vk[0].tolist(), "reached": Rk[0].tolist(),
                                    "regret": float((truth["oracle"][0][starts] - v[starts]).mean()),
                                    "success": float(r[starts].double().mean())}
        out["drivers"].append(d)
        tqdm.write(f"{name} s{s} type {k + 1}: regret meta {d['meta']['regret']:.3f} adapted {d['adapted']['regret']:.3f}"
              f" | the adapted model expects {float(V[1, 1] - V[0, 1]):+.3f} of its plan against the meta plan, the meta"
              f" model {float(V[1, 0] - V[0, 0]):+.3f}")
        sys.stdout.flush()
    return out


def mean_se(xs):
    m = sum(xs) / len(xs)
    se = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1) / len(xs)) if len(xs) > 1 else float("nan")
    return m, se


def candidates(d, kappas):
    """``[(kappa, value the adapted model expects, regret, success)]`` of driver record ``d``'s plans at ``kappas``."""
    out = []
    for k in kappas:
        if k in (0.0, 1.0):
            i, name = int(k), ("meta", "adapted")[int(k)]
            out.append((k, d["values"][i][1], d[name]["regret"], d[name]["success"]))
        else:
            c = d[f"kappa{k:g}"]
            out.append((k, c["values"][1], c["regret"], c["success"]))
    return out


def chosen(d, rule):
    """The (regret, success, kappa) of the plan that ``rule`` serves driver record ``d`` with."""
    if rule in ("adapted", "meta"):
        c = candidates(d, [1.0 if rule == "adapted" else 0.0])[0]
    elif rule.startswith("kappa "):  # fixed shrinkage: the model kappa of the way, for every driver
        c = candidates(d, [float(rule.split()[1])])[0]
    elif rule == "held-out":
        c = candidates(d, [1.0 if d["cross_entropy"]["adapted"] <= d["cross_entropy"]["meta"] else 0.0])[0]
    else:  # guarded over the path points: the highest value the adapted model expects, the later on a tie
        cs = candidates(d, GUARDS[rule])
        best = max(c[1] for c in cs)
        c = [c for c in cs if c[1] >= best][-1]
    return c[2], c[3], c[0]


GUARDS = {"guarded": (0.0, 0.25, 0.5, 0.75, 1.0), "guarded-2": (0.0, 1.0)}
RULES = ("adapted", "meta", "guarded", "guarded-2", "held-out")
FIXED = ("kappa 0.25", "kappa 0.5", "kappa 0.75")
"""Fixed shrinkage, in the summary only (its kappa would be picked on the drivers it is measured on)."""
IN_FAMILY = ("paper", "four_lanes", "attention")


def report(args):
    print("| set | driver | seeds | " + " | ".join(RULES) + " | guarded: kappa chosen | guarded - meta (s.e.) | "
          "guarded beyond meta + 1 s.e. |")
    print("| --- | --- | --- |" + " --- |" * (len(RULES) + 3))
    totals = {r: [0, 0, []] for r in RULES + FIXED}  # drivers hurt beyond noise, in-family drivers lost, every regret
    for name in args.sets.split(","):
        runs = [json.load(open(p)) for s in range(args.seeds)
                if os.path.exists(p := os.path.join(args.out, name, f"s{s}.json"))]
        for k in range(len(runs[0]["drivers"]) if runs else 0):
            ds = [r["drivers"][k] for r in runs]
            res = {r: [chosen(d, r) for d in ds] for r in RULES + FIXED}
            stat = {r: (mean_se([x[0] for x in v]), sum(x[1] for x in v) / len(v)) for r, v in res.items()}
            (mm, ms), _ = stat["meta"]
            (am, _), asuc = stat["adapted"]
            for r in RULES + FIXED:
                (m, _), suc = stat[r]
                totals[r][0] += m > mm + ms
                totals[r][1] += name in IN_FAMILY and (m > am + 0.05 or suc < asuc - 0.01)
                totals[r][2] += [x[0] for x in res[r]]
            diff = mean_se([g[0] - m[0] for g, m in zip(res["guarded"], res["meta"])])
            cells = " | ".join(f"{stat[r][0][0]:.2f} ± {stat[r][0][1]:.2f} / {100 * stat[r][1]:.0f} %" for r in RULES)
            print(f"| {name} | {k + 1} | {len(ds)} | {cells} | {', '.join(f'{x[2]:g}' for x in res['guarded'])} | "
                  f"{diff[0]:+.2f} ({diff[1]:.2f}) | {'**yes**' if stat['guarded'][0][0] > mm + ms else 'no'} |")
    print()
    print("| rule | drivers whose regret is beyond meta + 1 s.e. | in-family drivers lost (regret > adapted + 0.05 or "
          "success < adapted - 1 point) | mean regret, every driver and seed |")
    print("| --- | --- | --- | --- |")
    for r in RULES + FIXED:
        h, lost, regs = totals[r]
        print(f"| {r} | {h} | {lost} | {sum(regs) / max(len(regs), 1):.3f} |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--sets", default=",".join(SETS))
    p.add_argument("--out", default="experiments/out/never_hurts")
    p.add_argument("--report-only", action="store_true")
    p.add_argument("--kappas", default="0.25,0.5,0.75", help="also plan with the models between meta and adapted at "
                   "these fractions of the way (comma-separated)")
    args = p.parse_args(argv)
    args.kappas = [float(x) for x in args.kappas.split(",") if x.strip()]
    if not args.report_only:
        from tqdm import tqdm
        todo = [(name, s) for name in args.sets.split(",") for s in range(args.seeds)
                if not os.path.exists(os.path.join(args.out, name, f"s{s}.json"))]
        for name, s in tqdm(todo, desc="never_hurts_study", unit="run"):
            path = os.path.join(args.out, name, f"s{s}.json")
            res = study(args, name, s)
            with open(path + ".tmp", "w") as f:
                json.dump(res, f)
            os.replace(path + ".tmp", path)
    report(args)


if __name__ == "__main__":
    main()
