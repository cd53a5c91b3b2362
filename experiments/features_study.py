#!/usr/bin/env python3
"""The structured driver model (SPEC 10): its step sizes, what adaptation recovers, and what
meta-learning buys over a pooled maximum-likelihood fit.

``python experiments/features_study.py --seeds 5 --set goal_reward=arrival`` runs, for each seed
(768432 + s; the seed changes the data, the initial w and the sampling):

1. meta-training of w for every (inner alpha, outer beta) of the grid; the pair with the lowest
   held-out cross-entropy after adaptation (what MAML optimizes: one adaptation per type at the
   config's ``adapt.features_alpha``, held-out data the last 50 trees of each type, mean over
   seeds and types) is chosen;
2. the pooled fit: the same loop with alpha = 0, i.e. stochastic gradient descent on the
   cross-entropy of all types' data together (maximum likelihood, no MAML), at the chosen beta;
3. adaptation (Alg. 3, C and K from the config) of the chosen meta w and of the pooled w, for
   every adaptation step size of its grid, ``--draws`` draws per type (different tree samples):
   held-out cross-entropy, the coefficient error |w - c_true| (on the effective coefficients,
   ``torchstack.learn.features.effective_coefficients``), whether the adapted w is nearest its own type,
   and the planning outcome from every start state.

Writes ``OUT/study.json`` and prints the tables of docs/results.md ("The structured driver model").
"""
import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from torchstack.config import load_config  # noqa: E402
from torchstack.drive.planning.drives import run_episode  # noqa: E402
from torchstack.drive.planning.plans import make_plan
from torchstack.game.scenario import build_tables, state_of  # noqa: E402
from torchstack.learn.adaptation import adapt_parameters  # noqa: E402
from torchstack.learn.data import TreeIndex  # noqa: E402
from torchstack.learn.features import effective_coefficients, nearest_type, true_coefficients  # noqa: E402
from torchstack.learn.meta import predictive_loss  # noqa: E402
from torchstack.learn.models import StructuredModel  # noqa: E402
from torchstack.training import fresh_state, held_out, load_or_generate_data, sample_batch, training_pool  # noqa: E402


def floats(text):
    return [float(x) for x in text.split(",") if x.strip()]


def fit(model, config, pool, state, alpha, beta, iterations, snapshots=()):
    """Meta-training (alpha > 0) or the pooled fit (alpha = 0) from ``state``: returns w, or with
    ``snapshots`` a dict iteration -> w after that many iterations."""
    w, seen = state.params, {}
    for i in range(max(iterations, *snapshots) if snapshots else iterations):
        _, tr, te = sample_batch(config, pool, state.generator)
        w, _ = model.meta_iteration(w, tr, te, alpha, beta)
        if i + 1 in snapshots:
            seen[i + 1] = w
    return seen if snapshots else w


def adapted_ce(model, tables, config, pool, hold, w, seed):
    """Held-out cross-entropy after one adaptation per type, per type."""
    return [predictive_loss(tables, model.utility(adapt_parameters(
        model, w, pool.of_type(k), config.adapt, torch.Generator().manual_seed(seed))), hold.of_type(k))
        for k in range(config.scenario.num_types)]


def success(tables, model, w, k, starts, max_steps):
    plan = make_plan(tables, model.utility(w), k)
    eps = [run_episode(tables, plan, k, s, max_steps) for s in starts]
    return sum(e.reached for e in eps) / len(eps), sum(e.total_reward for e in eps) / len(eps)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--config")
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--alphas", default="0.01,0.1", help="inner step sizes of meta-training")
    p.add_argument("--betas", default="0.01,0.04,0.1", help="outer step sizes of meta-training")
    p.add_argument("--adapt-alphas", default="0.01,0.03,0.1,0.3")
    p.add_argument("--draws", type=int, default=4, help="adaptation draws per (seed, type, step size)")
    p.add_argument("--iters", type=int, help="meta iterations (default train.features_iterations)")
    p.add_argument("--data-dir", default="data")
    p.add_argument("--out", default="experiments/out/features")
    p.add_argument("--report-only", action="store_true", help="print the tables and figure of OUT/study.json")
    args = p.parse_args(argv)
    if args.report_only:
        with open(os.path.join(args.out, "study.json")) as f:
            result = json.load(f)
        print(report(result))
        figure(result, os.path.join(args.out, "fig_coefficient_recovery.png"))
        return 0
    torch.set_default_dtype(torch.float64)
    os.makedirs(args.out, exist_ok=True)
    base = load_config(args.config, args.set + ["train.model=features"])
    iters = args.iters or base.train.features_iterations
    t0 = time.time()
    runs, seeds = [], []
    for s in range(args.seeds):
        config = load_config(args.config, args.set + ["train.model=features", f"seed={base.scenario.seed + s}"])
        tables = build_tables(config.scenario)
        records, _, _ = load_or_generate_data(config, tables, args.data_dir)
        pool, hold = training_pool(config, records), held_out(config, records)
        index = TreeIndex.build(pool)
        model = StructuredModel(tables)
        metas = {}
        for a in floats(args.alphas):
            for b in floats(args.betas):
                w = fit(model, config, index, fresh_state(config, tables), a, b, iters)
                n = config.scenario.num_types
                ce = [predictive_loss(tables, model.utility(w), hold.of_type(k)) for k in range(n)]
                ad = adapted_ce(model, tables, config, pool, hold, w, 1000 * s + 999)
                metas[(a, b)] = w
                runs.append({"seed": s, "alpha": a, "beta": b, "w": w.tolist(), "held_out_ce": ce,
                             "adapted_held_out_ce": ad})
                print(f"seed {s} alpha {a} beta {b}: held-out CE {sum(ce) / n:.4f}, after adaptation "
                      f"{sum(ad) / n:.4f} ({time.time() - t0:.0f} s)", flush=True)
        seeds.append((config, tables, model, pool, hold, metas))
    # 1. the (alpha, beta) with the lowest mean held-out cross-entropy after adaptation
    grid = {(r["alpha"], r["beta"]) for r in runs}

    def grid_mean(key):
        return {ab: sum(sum(r[key]) / len(r[key]) for r in runs if (r["alpha"], r["beta"]) == ab) / args.seeds
                for ab in grid}
    mean_ce, mean_adapted = grid_mean("held_out_ce"), grid_mean("adapted_held_out_ce")
    best = min(sorted(grid), key=lambda ab: mean_adapted[ab])
    print(f"chosen meta step sizes: alpha {best[0]}, beta {best[1]} (held-out CE after adaptation "
          f"{mean_adapted[best]:.4f})", flush=True)
    # 1b. the iteration count: the chosen pair after fewer and more iterations
    lengths = {}
    for s, (config, tables, model, pool, hold, metas) in enumerate(seeds):
        snaps = fit(model, config, TreeIndex.build(pool), fresh_state(config, tables), *best,
                    iters, snapshots=tuple(sorted({iters // 3, iters, 2 * iters})))
        for n_it, w in snaps.items():
            ad = adapted_ce(model, tables, config, pool, hold, w, 1000 * s + 999)
            lengths.setdefault(n_it, []).append(sum(ad) / len(ad))
        print(f"seed {s}: iteration counts {sorted(snaps)} done ({time.time() - t0:.0f} s)", flush=True)
    lengths = {n_it: sum(v) / len(v) for n_it, v in sorted(lengths.items())}
    draws = []
    for s, (config, tables, model, pool, hold, metas) in enumerate(seeds):
        index = TreeIndex.build(pool)
        pooled = fit(model, config, index, fresh_state(config, tables), 0.0, best[1], iters)
        obstacles = set(map(tuple, config.scenario.obstacles))
        starts = [x for x in range(config.scenario.num_states)
                  if tuple(state_of(config.scenario, x)[:2]) not in obstacles and not tables.goal_mask[x]]
        truth = true_coefficients(tables)
        for init, w0 in (("meta", metas[best]), ("pooled", pooled)):
            for k in range(config.scenario.num_types):
                err0 = float((effective_coefficients(w0) - effective_coefficients(truth[k])).norm())
                ce0 = predictive_loss(tables, model.utility(w0), hold.of_type(k))
                sr0, rw0 = success(tables, model, w0, k, starts, config.step_limit)
                sro, rwo = success(tables, model, truth[k], k, starts, config.step_limit)
                draws.append({"seed": s, "init": init, "type": k + 1, "adapt_alpha": 0.0, "draw": 0, "w": w0.tolist(),
                              "error": err0, "nearest_own": nearest_type(w0, tables) == k, "held_out_ce": ce0,
                              "success": sr0, "reward": rw0, "oracle_success": sro, "oracle_reward": rwo})
                for aa in floats(args.adapt_alphas):
                    for d in range(args.draws):
                        gen = torch.Generator().manual_seed(1000 * s + d)
                        w = adapt_parameters(model, w0, pool.of_type(k), config.adapt, gen, alpha=aa)
                        sr, rw = success(tables, model, w, k, starts, config.step_limit)
                        draws.append({"seed": s, "init": init, "type": k + 1, "adapt_alpha": aa, "draw": d,
                                      "w": w.tolist(),
                                      "error": float((effective_coefficients(w) - effective_coefficients(truth[k])).norm()),
                                      "nearest_own": nearest_type(w, tables) == k,
                                      "held_out_ce": predictive_loss(tables, model.utility(w), hold.of_type(k)),
                                      "success": sr, "reward": rw, "oracle_success": sro, "oracle_reward": rwo})
            print(f"seed {s} {init}: adaptation done ({time.time() - t0:.0f} s)", flush=True)
    result = {"config": base.to_dict(), "iterations": iters, "seeds": args.seeds, "meta_runs": runs,
              "meta_mean_ce": {f"{a},{b}": v for (a, b), v in mean_ce.items()},
              "adapted_mean_ce": {f"{a},{b}": v for (a, b), v in mean_adapted.items()},
              "adapt_alpha": base.adapt.features_alpha, "chosen": list(best),
              "iteration_counts": {str(k): v for k, v in lengths.items()}, "draws": draws}
    with open(os.path.join(args.out, "study.json.tmp"), "w") as f:
        json.dump(result, f)
    os.replace(os.path.join(args.out, "study.json.tmp"), os.path.join(args.out, "study.json"))
    print(report(result))
    figure(result, os.path.join(args.out, "fig_coefficient_recovery.png"))
    return 0


def figure(r, path):
    """True, meta and adapted coefficients per type at the chosen adaptation step size."""
    from torchstack.config import config_from_json_dict
    from torchstack.game.scenario import COEFFICIENTS, coefficient_vector
    from torchstack.plots import save_coefficient_figure
    cfg = config_from_json_dict(r["config"])
    true = [coefficient_vector(d.costs).tolist() for d in cfg.scenario.driver_types]
    d = r["draws"]
    aa = chosen_adapt_alpha(d)
    meta = [x["w"] for x in d if x["init"] == "meta" and x["adapt_alpha"] == 0.0 and x["type"] == 1]
    adapted = {k: [x["w"] for x in d if x["init"] == "meta" and x["adapt_alpha"] == aa and x["type"] == k + 1]
               for k in range(len(true))}
    save_coefficient_figure(path, COEFFICIENTS, true, meta, adapted,
                            title=f"{cfg.scenario.goal_reward}: adapted at alpha {aa}, {len(adapted[0])} draws per type")


def chosen_adapt_alpha(d) -> float:
    """The adaptation step size with the lowest mean held-out cross-entropy from the meta w."""
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    return min(sorted({x["adapt_alpha"] for x in d if x["adapt_alpha"]}),
               key=lambda aa: mean([x["held_out_ce"] for x in d if x["init"] == "meta" and x["adapt_alpha"] == aa]))


def report(r) -> str:
    """The markdown tables of one study."""
    lines = [f"meta-training, {r['iterations']} iterations, {r['seeds']} seeds: held-out cross-entropy of the meta w, "
             f"and after adaptation (adapt alpha {r['adapt_alpha']}, one draw per seed and type)",
             "| inner alpha | outer beta | held-out CE, meta | held-out CE, adapted |", "| --- | --- | --- | --- |"]
    for key, v in sorted(r["meta_mean_ce"].items()):
        a, b = key.split(",")
        chosen = " (chosen)" if [float(a), float(b)] == r["chosen"] else ""
        lines.append(f"| {a} | {b} | {v:.4f} | {r['adapted_mean_ce'][key]:.4f}{chosen} |")
    lines += ["", "the chosen pair after other iteration counts: held-out CE after adaptation (mean over seeds, types)",
              "| iterations | held-out CE, adapted |", "| --- | --- |"]
    lines += [f"| {k} | {v:.4f} |" for k, v in r["iteration_counts"].items()]
    d = r["draws"]
    types = sorted({x["type"] for x in d})
    mean = lambda xs: sum(xs) / len(xs) if xs else float("nan")  # noqa: E731
    lines += ["", "adaptation step size (mean over seeds, types and draws)",
              "| start | adapt alpha | held-out CE | coefficient error | nearest own type | success | regret |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for init in ("meta", "pooled"):
        for aa in sorted({x["adapt_alpha"] for x in d}):
            rows = [x for x in d if x["init"] == init and x["adapt_alpha"] == aa]
            lines.append(f"| {init} | {aa if aa else 'none (no adaptation)'} | {mean([x['held_out_ce'] for x in rows]):.4f} | "
                         f"{mean([x['error'] for x in rows]):.3f} | {mean([x['nearest_own'] for x in rows]):.2f} | "
                         f"{mean([x['success'] for x in rows]):.3f} | "
                         f"{mean([x['oracle_reward'] - x['reward'] for x in rows]):.3f} |")
    chosen_aa = chosen_adapt_alpha(d)
    lines += ["", f"per type at adapt alpha {chosen_aa} (lowest held-out CE from the meta w): "
              "coefficient error (adapted vs not), nearest own type, success over all starts, regret",
              "| type | draws | error meta -> adapted | error pooled -> adapted | nearest own (meta-adapted) | "
              "success adapted / meta / oracle | regret adapted / meta |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for t in types:
        pick = lambda init, aa: [x for x in d if x["type"] == t and x["init"] == init and x["adapt_alpha"] == aa]  # noqa: E731
        ma, m0, pa, p0 = pick("meta", chosen_aa), pick("meta", 0.0), pick("pooled", chosen_aa), pick("pooled", 0.0)
        lines.append(f"| {t} | {len(ma)} | {mean([x['error'] for x in m0]):.3f} -> {mean([x['error'] for x in ma]):.3f} | "
                     f"{mean([x['error'] for x in p0]):.3f} -> {mean([x['error'] for x in pa]):.3f} | "
                     f"{mean([x['nearest_own'] for x in ma]):.2f} | {mean([x['success'] for x in ma]):.3f} / "
                     f"{mean([x['success'] for x in m0]):.3f} / {mean([x['oracle_success'] for x in ma]):.3f} | "
                     f"{mean([x['oracle_reward'] - x['reward'] for x in ma]):.3f} / "
                     f"{mean([x['oracle_reward'] - x['reward'] for x in m0]):.3f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
