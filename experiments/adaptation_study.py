#!/usr/bin/env python3
"""Does adaptation adapt? Held-out cross-entropy, offset-free utility distance and planning
outcomes of the meta, adapted, scratch and true utilities (issue 8).

    python experiments/adaptation_study.py --ckpts 'experiments/out/seed?.pt' --out experiments/out/study
    python experiments/adaptation_study.py --ckpts 'experiments/out/seed?-fo.pt' --out experiments/out/study-fo \
        --alphas 0.01,0.3 --budgets 10

Phase 1 sweeps the step size at the paper's budget (K = 10 trees, C = 20 iterations); the step
size with the lowest mean held-out cross-entropy (over seeds and types) is then used in phase 2,
which sweeps the budget K, beside the paper's alpha = 0.01. Every setting is adapted from the
meta utility and (phase 2 and the paper setting) from an uninformed utility (zeros: ``scratch``).
Held-out data: the last ``adapt.held_out_trees`` trees of each type, never used for adaptation.
"""
import argparse
import glob
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

EVAL_AT = (0, 1, 2, 5, 10, 20)


def adapt_curve(tables, g0, pool, held, alpha, K, C, seed, eval_at):
    """Alg. 3 from ``g0`` with held-out cross-entropy after the iterations in ``eval_at``."""
    from torchstack.learn.meta import adapt_iteration, predictive_loss
    gen = torch.Generator().manual_seed(seed)
    trees = torch.unique(pool.tree)
    g, curve = g0.clone(), {}
    if 0 in eval_at:
        curve[0] = predictive_loss(tables, g, held)
    for it in range(1, C + 1):
        chosen = trees[torch.randperm(trees.numel(), generator=gen)[:K]]
        g = adapt_iteration(tables, g, pool.select(torch.isin(pool.tree, chosen)), alpha)
        if it in eval_at:
            curve[it] = predictive_loss(tables, g, held)
    return g, curve


def planning_outcome(tables, model, k, starts, max_steps):
    from torchstack.drive.planning.drives import run_episode
    from torchstack.drive.planning.plans import make_plan
    plan = make_plan(tables, model, k)
    eps = [run_episode(tables, plan, k, s, max_steps) for s in starts]
    return {"success_rate": float(np.mean([e.reached for e in eps])),
            "mean_steps": float(np.mean([e.steps for e in eps])),
            "mean_reward": float(np.mean([e.total_reward for e in eps]))}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpts", default="experiments/out/seed?.pt", help="glob of meta checkpoints (one per seed)")
    p.add_argument("--alphas", default="0.01,0.04,0.1,0.3,1.0")
    p.add_argument("--budgets", default="1,5,10,25")
    p.add_argument("--iters", type=int, default=20, help="C")
    p.add_argument("--types", default="1,2,3,4,5")
    p.add_argument("--out", default="experiments/out/study")
    p.add_argument("--data-dir", default="data")
    p.add_argument("--no-planning", action="store_true")
    args = p.parse_args()
    torch.set_default_dtype(torch.float64)
    from torchstack.checkpoint import load_checkpoint
    from torchstack.game.scenario import build_tables, state_of
    from torchstack.learn.meta import offset_free_distance, predictive_loss
    from torchstack.plots import plt
    from torchstack.training import held_out, load_or_generate_data, training_pool

    files = sorted(glob.glob(args.ckpts))
    if not files:
        raise SystemExit(f"adaptation_study.py: error: no checkpoint matches {args.ckpts!r}")
    alphas = [float(a) for a in args.alphas.split(",")]
    budgets = [int(k) for k in args.budgets.split(",")]
    types = [int(t) - 1 for t in args.types.split(",")]
    eval_at = tuple(i for i in EVAL_AT if i <= args.iters) + ((args.iters,) if args.iters not in EVAL_AT else ())
    os.makedirs(args.out, exist_ok=True)
    rows = []  # one per (seed, type, init, alpha, K)
    plans = []
    t_start = time.time()
    seeds_data = []
    for f in files:
        ck = load_checkpoint(f, kind="meta")
        if ck["model"] != "tabular":  # this study measures the tabular model's offsets; see features_study.py
            raise SystemExit(f"adaptation_study.py: error: {f} is a {ck['model']} checkpoint; this study is for the "
                             "tabular model (the features model has experiments/features_study.py)")
        cfg = ck["config"]
        tables = build_tables(cfg.scenario)
        records, _, _ = load_or_generate_data(cfg, tables, args.data_dir)
        seeds_data.append((f, ck, cfg, tables, training_pool(cfg, records), held_out(cfg, records)))

    def run(setting_list, inits):
        for f, ck, cfg, tables, pool, held in seeds_data:
            for k in types:
                pk, hk = pool.of_type(k), held.of_type(k)
                visited = torch.unique(hk.state)
                for init in inits:
                    g0 = ck["utility"] if init == "meta" else torch.zeros_like(ck["utility"])
                    for alpha, K in setting_list:
                        if any(r["ckpt"] == f and r["type"] == k + 1 and r["init"] == init and r["alpha"] == alpha
                               and r["K"] == K for r in rows):
                            continue
                        g, curve = adapt_curve(tables, g0, pk, hk, alpha, K, args.iters, cfg.scenario.seed + k, eval_at)
                        row = {"ckpt": f, "seed": cfg.scenario.seed, "type": k + 1, "init": init, "alpha": alpha,
                               "K": K,
                               "cross_entropy": {str(i): v for i, v in curve.items()},
                               "distance": offset_free_distance(g, tables.driver_reward[k], visited),
                               "distance_before": offset_free_distance(g0, tables.driver_reward[k], visited)}
                        rows.append(row)
                        row["_g"] = g
                print(f"  {os.path.basename(f)} type {k + 1} done ({time.time() - t_start:.0f} s)", flush=True)

    # phase 1: step sizes at the paper's budget; the paper's setting from scratch too
    run([(a, 10) for a in alphas], ["meta"])
    run([(0.01, 10)], ["scratch"])
    final = lambda r: r["cross_entropy"][str(args.iters)]  # noqa: E731
    mean_ce = {a: float(np.mean([final(r) for r in rows if r["init"] == "meta" and r["K"] == 10 and r["alpha"] == a]))
               for a in alphas}
    best_alpha = min(mean_ce, key=mean_ce.get)
    print(f"phase 1: mean held-out cross-entropy after {args.iters} iterations by alpha: "
          + ", ".join(f"{a}: {v:.3f}" for a, v in mean_ce.items()) + f" -> alpha* = {best_alpha}", flush=True)
    # phase 2: budgets at the paper's alpha and at alpha*
    settings2 = sorted({(a, K) for a in (0.01, best_alpha) for K in budgets})
    run(settings2, ["meta"])
    run([(best_alpha, K) for K in budgets], ["scratch"])

    # reference rows: the meta utility itself and the true utility
    refs = []
    for f, ck, cfg, tables, pool, held in seeds_data:
        for k in types:
            hk = held.of_type(k)
            refs.append({"ckpt": f, "seed": cfg.scenario.seed, "type": k + 1,
                         "meta_cross_entropy": predictive_loss(tables, ck["utility"], hk),
                         "true_cross_entropy": predictive_loss(tables, tables.driver_reward[k], hk)})
    # planning outcomes over all start states
    if not args.no_planning:
        for f, ck, cfg, tables, pool, held in seeds_data:
            obst = set(map(tuple, cfg.scenario.obstacles))
            starts = [s for s in range(cfg.scenario.num_states)
                      if tuple(state_of(cfg.scenario, s)[:2]) not in obst and not tables.goal_mask[s]]
            for k in types:
                base = {"ckpt": f, "seed": cfg.scenario.seed, "type": k + 1}
                plans.append({**base, "scheme": "meta", **planning_outcome(tables, ck["utility"], k, starts,
                                                                           cfg.step_limit)})
                plans.append({**base, "scheme": "oracle", **planning_outcome(tables, tables.driver_reward[k], k,
                                                                             starts, cfg.step_limit)})
                plans.append({**base, "scheme": "driver-only", **planning_outcome(tables, None, k, starts,
                                                                                  cfg.step_limit)})
                for r in rows:
                    if r["ckpt"] == f and r["type"] == k + 1 and (r["K"] == 10 or r["alpha"] in (0.01, best_alpha)):
                        name = f"{'adapted' if r['init'] == 'meta' else 'scratch'} alpha={r['alpha']} K={r['K']}"
                        plans.append({**base, "scheme": name, **planning_outcome(tables, r["_g"], k, starts,
                                                                                 cfg.step_limit)})
            print(f"  planning {os.path.basename(f)} done ({time.time() - t_start:.0f} s)", flush=True)
    for r in rows:
        r.pop("_g", None)
    result = {"checkpoints": files, "alphas": alphas, "budgets": budgets, "iterations": args.iters,
              "best_alpha": best_alpha, "mean_final_cross_entropy_by_alpha": mean_ce, "adaptation": rows,
              "references": refs, "planning": plans, "seconds": time.time() - t_start}
    with open(os.path.join(args.out, "adaptation_study.json"), "w") as fh:
        json.dump(result, fh, indent=1)
    summarize(result, args.out, plt)


def summarize(res, out, plt):
    rows, refs, plans = res["adaptation"], res["references"], res["planning"]
    types = sorted({r["type"] for r in refs})
    C = res["iterations"]
    # figure 1: cross-entropy against iterations, panel per type, curve per alpha (K = 10)
    fig, axes = plt.subplots(1, len(types), figsize=(3.2 * len(types), 3.2), squeeze=False, sharey=False)
    for i, t in enumerate(types):
        ax = axes[0, i]
        for a in res["alphas"]:
            sel = [r for r in rows if r["type"] == t and r["init"] == "meta" and r["K"] == 10 and r["alpha"] == a]
            if not sel:
                continue
            its = sorted(int(k) for k in sel[0]["cross_entropy"])
            arr = np.array([[r["cross_entropy"][str(j)] for j in its] for r in sel])
            ax.errorbar(its, arr.mean(0), yerr=arr.std(0), label=f"alpha={a}", capsize=2)
        sel = [r for r in rows if r["type"] == t and r["init"] == "scratch" and r["K"] == 10 and r["alpha"] == 0.01]
        if sel:
            its = sorted(int(k) for k in sel[0]["cross_entropy"])
            arr = np.array([[r["cross_entropy"][str(j)] for j in its] for r in sel])
            ax.plot(its, arr.mean(0), "k:", label="scratch alpha=0.01")
        ax.axhline(np.mean([r["true_cross_entropy"] for r in refs if r["type"] == t]), color="k", ls="--",
                   label="true utility")
        ax.set_title(f"type {t}")
        ax.set_xlabel("adaptation iteration")
        if i == 0:
            ax.set_ylabel("held-out cross-entropy")
    axes[0, -1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "fig_cross_entropy_vs_iterations.png"), dpi=100)
    plt.close(fig)
    # figure 2: success rate against budget
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for a in sorted({0.01, res["best_alpha"]}):
        for init, ls in (("adapted", "-"), ("scratch", ":")):
            xs, ys = [], []
            for K in res["budgets"]:
                sel = [p["success_rate"] for p in plans if p["scheme"] == f"{init} alpha={a} K={K}"]
                if sel:
                    xs.append(K)
                    ys.append(np.mean(sel))
            if xs:
                ax.plot(xs, ys, ls, marker="o", label=f"{init}, alpha={a}")
    for scheme, c in (("meta", "tab:gray"), ("oracle", "k"), ("driver-only", "tab:red")):
        sel = [p["success_rate"] for p in plans if p["scheme"] == scheme]
        if sel:
            ax.axhline(np.mean(sel), color=c, ls="--", label=scheme)
    ax.set_xscale("log")
    ax.set_xlabel("trees per adaptation iteration K")
    ax.set_ylabel("success rate (all starts, all types)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "fig_success_vs_budget.png"), dpi=100)
    plt.close(fig)
    # printed summary
    print(f"\nheld-out cross-entropy after {C} iterations (mean over {len(res['checkpoints'])} seeds):")
    print("type | meta | adapted a=0.01 K=10 | adapted a*=%g K=10 | scratch a=0.01 K=10 | true" % res["best_alpha"])
    for t in types:
        m = lambda **kw: np.mean([r["cross_entropy"][str(C)] for r in rows if r["type"] == t and all(r[k] == v for k, v in kw.items())])  # noqa: E731
        print(f"{t} | {np.mean([r['meta_cross_entropy'] for r in refs if r['type'] == t]):.3f} | "
              f"{m(init='meta', alpha=0.01, K=10):.3f} | {m(init='meta', alpha=res['best_alpha'], K=10):.3f} | "
              f"{m(init='scratch', alpha=0.01, K=10):.3f} | {np.mean([r['true_cross_entropy'] for r in refs if r['type'] == t]):.3f}")
    if plans:
        print("\nplanning over all start states (mean over seeds and types):")
        for scheme in sorted({p["scheme"] for p in plans}):
            sel = [p for p in plans if p["scheme"] == scheme]
            print(f"  {scheme:<28} success {np.mean([p['success_rate'] for p in sel]):.3f}  steps "
                  f"{np.mean([p['mean_steps'] for p in sel]):.2f}  reward {np.mean([p['mean_reward'] for p in sel]):.2f}")


if __name__ == "__main__":
    main()
